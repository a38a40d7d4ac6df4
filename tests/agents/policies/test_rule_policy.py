"""CautiousRulePolicy and ConstantPolicy on constructed observations."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.policies.constant import ACTION_INDEX, ConstantPolicy
from agents.policies.rule import (
    CautiousRuleConfig,
    CautiousRulePolicy,
    desired_gap_m,
    lane_gaps,
    rule_config,
    stopping_speed_mps,
    within_clear_range,
)
from detector.errors import ConfigError
from mcff_gym.observation import (
    CLEAR_RANGE_HORIZON_M,
    DX_SCALE_M,
    DY_SCALE_M,
    LENGTH_SCALE_M,
    MAX_HALF_WIDTH_M,
    MAX_SPEED_MPS,
    OBJ_DX,
    OBJ_DY,
    OBJ_HALF_X,
    OBJ_HALF_Y,
    OBJ_LENGTH,
    OBJ_MAU,
    OBJ_VX,
    OBJ_WIDTH,
    OBJECT_FEATURES,
    WIDTH_SCALE_M,
)

K = 10
SLOWER = ACTION_INDEX["SLOWER"]
CONFIG = CautiousRuleConfig()


def _obs(
    cars: list[dict[str, float]], speed_mps: float = 25.0, lane: int = 1, lanes: int = 3
) -> dict[str, np.ndarray]:
    """One observation with ``cars`` (dx, dy, half_x, half_y, mau, vx in metres and m/s)."""
    objects = np.zeros((K, OBJECT_FEATURES), dtype=np.float32)
    mask = np.zeros(K, dtype=np.float32)
    for i, car in enumerate(cars):
        objects[i, OBJ_DX] = car["dx"] / DX_SCALE_M
        objects[i, OBJ_DY] = car.get("dy", 0.0) / DY_SCALE_M
        objects[i, OBJ_LENGTH] = 5.0 / LENGTH_SCALE_M
        objects[i, OBJ_WIDTH] = 2.0 / WIDTH_SCALE_M
        objects[i, OBJ_HALF_X] = car.get("half_x", 0.0) / MAX_HALF_WIDTH_M
        objects[i, OBJ_HALF_Y] = car.get("half_y", 0.0) / MAX_HALF_WIDTH_M
        objects[i, OBJ_MAU] = car.get("mau", 0.0) / MAX_HALF_WIDTH_M
        objects[i, OBJ_VX] = car.get("vx", 0.0) / MAX_SPEED_MPS
        mask[i] = 1.0
    ego = np.array(
        [speed_mps / MAX_SPEED_MPS, 0.0, 1.0, lane / max(1, lanes - 1), 0.0, 0.5],
        dtype=np.float32,
    )
    return {"ego": ego, "objects": objects, "mask": mask, "scene": np.zeros(3, np.float32)}


def _act(cars: list[dict[str, float]], **kwargs: Any) -> int:
    action, state = CautiousRulePolicy().predict(_obs(cars, **kwargs))
    assert np.shape(action) == () and state.shape == (1, 3)
    return int(action)


def test_desired_gap_is_idm() -> None:
    # s0 + v T + v dv / (2 sqrt(ab)) = 5 + 20 * 1.5 + 20 * 6 / (2 sqrt(15))
    expected = 5.0 + 30.0 + 120.0 / (2.0 * np.sqrt(15.0))
    assert desired_gap_m(20.0, 6.0, CONFIG) == pytest.approx(expected)
    assert desired_gap_m(0.0, -3.0, CONFIG) == pytest.approx(CONFIG.min_gap_m)


def _braking_distance(half_x: float, mau: float) -> float:
    """Centre distance of a same-speed lead below which the rule brakes (closed form)."""
    return float(desired_gap_m(25.0, 0.0, CONFIG)) + 5.0 + half_x + CONFIG.mau_margin * mau


@settings(max_examples=30, deadline=None)
@given(
    half_x=st.floats(0.0, 5.0),
    mau=st.floats(0.0, 5.0),
    extra=st.floats(0.5, 5.0),
)
def test_wider_bounds_brake_earlier(half_x: float, mau: float, extra: float) -> None:
    # Both ego neighbours blocked by a car right beside it, so braking is the only way out.
    beside = [{"dx": 0.0, "dy": 4.0}, {"dx": 0.0, "dy": -4.0}]
    narrow = _braking_distance(half_x, mau)
    wide = _braking_distance(half_x + extra, mau + extra)
    assert wide == pytest.approx(narrow + extra * (1.0 + CONFIG.mau_margin))
    for dx, expect_narrow, expect_wide in ((narrow - 0.2, True, True), (narrow + 0.2, False, True)):
        lead_narrow = {"dx": dx, "half_x": half_x, "mau": mau}
        lead_wide = {"dx": dx, "half_x": half_x + extra, "mau": mau + extra}
        assert (_act([lead_narrow, *beside]) == SLOWER) is expect_narrow
        assert (_act([lead_wide, *beside]) == SLOWER) is expect_wide


def test_uncertain_neighbour_blocks_own_lane() -> None:
    # A car 20 m ahead in the left lane: no lead with tight bounds, a lead with wide lateral ones.
    beside = [{"dx": 0.0, "dy": -4.0}]
    sure = {"dx": 20.0, "dy": 4.0, "half_y": 0.2}
    unsure = {"dx": 20.0, "dy": 4.0, "half_y": 2.0}
    assert _act([sure, *beside]) != SLOWER
    assert _act([unsure, *beside]) == SLOWER


def test_lane_change_only_when_safe() -> None:
    lead = {"dx": 25.0}
    # Right lane empty -> move right rather than brake.
    assert _act([lead]) == ACTION_INDEX["LANE_RIGHT"]
    # A car alongside on the right, left free -> move left.
    assert _act([lead, {"dx": -2.0, "dy": -4.0}]) == ACTION_INDEX["LANE_LEFT"]
    # A fast follower closing in the left lane too -> brake.
    follower = {"dx": -15.0, "dy": 4.0, "vx": 10.0}
    assert _act([lead, {"dx": -2.0, "dy": -4.0}, follower]) == SLOWER
    # In the leftmost lane, there is no lane to the left.
    assert _act([lead, {"dx": -2.0, "dy": -4.0}], lane=0) == SLOWER


def test_clear_road_accelerates_and_keeps_right() -> None:
    assert _act([], lane=2, speed_mps=20.0) == ACTION_INDEX["FASTER"]
    assert _act([], lane=2, speed_mps=30.0) == ACTION_INDEX["IDLE"]
    assert _act([], lane=1, speed_mps=30.0) == ACTION_INDEX["LANE_RIGHT"]


def test_a_lower_target_speed_slows_the_rule_down_to_it() -> None:
    slow_rule = CautiousRulePolicy(CautiousRuleConfig(target_speed_mps=15.0))
    for speed, expected in [(25.0, "SLOWER"), (15.4, "IDLE"), (15.0, "IDLE"), (10.0, "FASTER")]:
        action, _ = slow_rule.predict(_obs([], lane=2, speed_mps=speed))
        assert int(action) == ACTION_INDEX[expected], speed
    # Over the target it slows before it keeps right.
    action, _ = slow_rule.predict(_obs([], lane=1, speed_mps=25.0))
    assert int(action) == ACTION_INDEX["SLOWER"]


@pytest.mark.parametrize(("hold_s", "hz", "steps"), [(2.0, 1.0, 2), (2.0, 5.0, 10), (0.5, 5.0, 3)])
def test_lane_stays_unsafe_for_blind_hold_s_after_a_neighbour_vanishes(
    hold_s: float, hz: float, steps: int
) -> None:
    policy = CautiousRulePolicy(CautiousRuleConfig(blind_hold_s=hold_s, policy_frequency_hz=hz))
    assert policy.config.blind_hold_steps == steps  # ceil(hold_s * hz) decisions
    lead = {"dx": 25.0}
    right_blocked = {"dx": -2.0, "dy": -4.0}
    beside_left = {"dx": 1.0, "dy": 4.0}
    action, state = policy.predict(_obs([lead, right_blocked, beside_left]))
    assert int(action) == SLOWER
    # The car on the left drew alongside and left the sensors' view: still no LANE_LEFT.
    for _ in range(steps):
        action, state = policy.predict(_obs([lead, right_blocked]), state=state)
        assert int(action) == SLOWER
    action, state = policy.predict(_obs([lead, right_blocked]), state=state)
    assert int(action) == ACTION_INDEX["LANE_LEFT"]
    # A new episode forgets.
    policy.predict(
        _obs([lead, right_blocked, beside_left]), state=state, episode_start=np.ones(1, bool)
    )
    fresh, _ = policy.predict(_obs([lead, right_blocked]), state=None)
    assert int(fresh) == ACTION_INDEX["LANE_LEFT"]


def test_masked_slots_are_ignored() -> None:
    obs = _obs([{"dx": 10.0}], lane=2, speed_mps=20.0)
    obs["mask"][0] = 0.0
    action, _ = CautiousRulePolicy().predict(obs)
    assert int(action) == ACTION_INDEX["FASTER"]


def test_batched_predict_matches_single() -> None:
    cases = [
        _obs([{"dx": 25.0}]),
        _obs([], lane=2, speed_mps=20.0),
        _obs([{"dx": 30.0, "half_x": 8.0}, {"dx": 0.0, "dy": 4.0}, {"dx": 0.0, "dy": -4.0}]),
    ]
    batch = {key: np.stack([c[key] for c in cases]) for key in cases[0]}
    policy = CautiousRulePolicy()
    actions, _ = policy.predict(batch)
    assert actions.shape == (3,)
    assert list(actions) == [int(policy.predict(c)[0]) for c in cases]


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="clear_factor"):
        CautiousRuleConfig(clear_factor=0.5)
    with pytest.raises(ValueError, match="lanes_count"):
        CautiousRuleConfig(lanes_count=0)
    with pytest.raises(ValueError, match="policy_frequency_hz"):
        CautiousRuleConfig(policy_frequency_hz=0.0)
    with pytest.raises(ValueError, match="blind_hold_s"):
        CautiousRuleConfig(blind_hold_s=-1.0)


def test_rule_config_follows_the_envs_decision_rate() -> None:
    assert rule_config({}, {"policy_frequency_hz": 5}).policy_frequency_hz == 5.0
    assert rule_config({}, {"policy_frequency_hz": 5}).blind_hold_steps == 25  # 5 s
    assert rule_config({"policy_frequency_hz": 5}, {"policy_frequency_hz": 5}).blind_hold_s == 5
    assert rule_config({}, {}) == CautiousRuleConfig()
    with pytest.raises(ValueError, match=r"policy_frequency_hz=2 differs .* policy_frequency_hz=5"):
        rule_config({"policy_frequency_hz": 2}, {"policy_frequency_hz": 5})


def test_a_report_of_the_hold_in_decisions_replays_with_the_same_hold() -> None:
    # Reports written before blind_hold_s recorded blind_hold_steps (decisions).
    assert rule_config({"blind_hold_steps": 5}) == CautiousRuleConfig()
    at_5hz = rule_config({"blind_hold_steps": 5}, {"policy_frequency_hz": 5})
    assert (at_5hz.blind_hold_s, at_5hz.blind_hold_steps) == (1.0, 5)
    with pytest.raises(ValueError, match="not both"):
        rule_config({"blind_hold_steps": 5, "blind_hold_s": 5.0})
    with pytest.raises(ValueError, match="integer >= 0"):
        rule_config({"blind_hold_steps": -1})
    # The rate is checked before the hold is converted by it.
    with pytest.raises(ValueError, match="policy_frequency_hz must be finite and > 0"):
        rule_config({"blind_hold_steps": 5, "policy_frequency_hz": 0})


def test_rule_config_applies_overrides_and_names_unknown_fields() -> None:
    config = rule_config({"mau_margin": 2, "blind_hold_s": 3})
    assert config == CautiousRuleConfig(mau_margin=2.0, blind_hold_s=3.0)
    assert rule_config({}) == CautiousRuleConfig()
    with pytest.raises(ValueError, match=r"unknown CautiousRuleConfig field\(s\) \['gap'\]"):
        rule_config({"gap": 1.0})
    with pytest.raises(ValueError, match="mau_margin"):
        rule_config({"mau_margin": "wide"})


def test_constant_policy() -> None:
    obs = _obs([])
    action, state = ConstantPolicy("slower").predict(obs)
    assert int(action) == SLOWER and state is None
    batch = {key: np.stack([obs[key]] * 4) for key in obs}
    actions, _ = ConstantPolicy("IDLE").predict(batch)
    assert actions.shape == (4,) and set(actions.tolist()) == {ACTION_INDEX["IDLE"]}
    with pytest.raises(ValueError, match="action"):
        ConstantPolicy("BRAKE")


def _with_clear(obs: dict[str, np.ndarray], ranges_m: list[float]) -> dict[str, np.ndarray]:
    """``obs`` with a ``"clear_range"`` entry (metres per CLEAR_LANE_OFFSETS lane)."""
    return {**obs, "clear_range": np.asarray(ranges_m, np.float32) / CLEAR_RANGE_HORIZON_M}


CLEAR_RULE = CautiousRuleConfig(clear_range=True)


def test_clear_range_caps_speed_at_the_headway_it_certifies() -> None:
    # No car seen; the own lane's range R reads as a same-speed car: the rule brakes
    # when R + x_cam - l_ego / 2 < s0 + v T (closed form), and only with clear_range on.
    speed = 20.0
    needed = float(desired_gap_m(speed, 0.0, CONFIG))  # 5 + 20 * 1.5 = 35 m
    offset = CLEAR_RULE.camera_forward_m - 0.5 * CLEAR_RULE.ego_length_m
    lanes = {"lane": 0, "lanes": 1}  # one lane: no lane change can be chosen
    short = _with_clear(_obs([], speed_mps=speed, **lanes), [0, 0, needed - offset - 0.5, 0, 0])
    long = _with_clear(_obs([], speed_mps=speed, **lanes), [0, 0, 80.0, 0, 0])
    rule = CautiousRulePolicy(CautiousRuleConfig(clear_range=True, lanes_count=1))
    assert int(rule.predict(short)[0]) == SLOWER
    assert int(rule.predict(long)[0]) == ACTION_INDEX["FASTER"]
    # Without the option the same observation reads as an empty road.
    plain = CautiousRulePolicy(CautiousRuleConfig(lanes_count=1))
    assert int(plain.predict(short)[0]) == ACTION_INDEX["FASTER"]


def test_clear_range_binds_only_when_shorter_than_the_seen_gap() -> None:
    lead = {"dx": 30.0, "vx": -10.0}  # closing at 10 m/s on a car 30 m ahead
    obs = _obs([lead], speed_mps=25.0)
    gaps = lane_gaps(obs["objects"][None], obs["mask"][None], obs["ego"][None], CONFIG)
    far = within_clear_range(gaps, np.full((1, 5), 1.0), CLEAR_RULE)
    np.testing.assert_array_equal(far.front_m[:, 1], gaps.front_m[:, 1])
    np.testing.assert_array_equal(far.front_closing_mps[:, 1], [10.0])
    near = within_clear_range(gaps, np.full((1, 5), 10.0 / CLEAR_RANGE_HORIZON_M), CLEAR_RULE)
    offset = CLEAR_RULE.camera_forward_m - 0.5 * CLEAR_RULE.ego_length_m
    np.testing.assert_allclose(near.front_m[0], 10.0 + offset)
    np.testing.assert_array_equal(near.front_closing_mps[0], [0.0, 0.0, 0.0])
    # The lanes are read right, own, left from the (LL, L, ego, R, RR) entries.
    ranges = np.array([[0.0, 0.5, 0.25, 0.75, 0.0]])
    mapped = within_clear_range(
        lane_gaps(np.zeros((1, K, OBJECT_FEATURES)), np.zeros((1, K)), obs["ego"][None], CONFIG),
        ranges,
        CLEAR_RULE,
    )
    np.testing.assert_allclose(
        mapped.front_m[0], ranges[0, [3, 2, 1]] * CLEAR_RANGE_HORIZON_M + offset
    )


@settings(max_examples=50, deadline=None)
@given(
    gap=st.floats(0.0, 200.0),
    reaction=st.floats(0.0, 2.0),
    decel=st.floats(0.5, 10.0),
    min_gap=st.floats(0.0, 10.0),
)
def test_stopping_speed_is_the_root_of_the_stopping_distance(
    gap: float, reaction: float, decel: float, min_gap: float
) -> None:
    v = float(stopping_speed_mps(np.array(gap), reaction, decel, min_gap))
    assert v >= 0.0
    # v tau + v^2 / (2 b) = gap - s0 where the gap exceeds s0, else a standstill.
    assert v * reaction + v**2 / (2 * decel) == pytest.approx(max(gap - min_gap, 0.0), abs=1e-9)


def test_stopping_speed_known_values() -> None:
    # No reaction time: v = sqrt(2 b (gap - s0)) = sqrt(2 * 5 * 10) = 10 m/s.
    assert float(stopping_speed_mps(np.array(15.0), 0.0, 5.0, 5.0)) == pytest.approx(10.0)
    # 1 s to react, b = 5: 10 m/s covers 10 m + 10 m braking = 20 m.
    assert float(stopping_speed_mps(np.array(25.0), 1.0, 5.0, 5.0)) == pytest.approx(10.0)
    np.testing.assert_array_equal(stopping_speed_mps(np.array([0.0, 5.0]), 1.0, 5.0, 5.0), 0.0)
    # A reaction time whose square underflows still gives a standstill, not -tau.
    assert float(stopping_speed_mps(np.array(0.0), 1e-168, 1.0, 0.0)) == 0.0


STOP_RULE = CautiousRuleConfig(
    clear_range=True, clear_range_reading="stop", policy_frequency_hz=5.0
)


def _range_for_speed(v: float, config: CautiousRuleConfig) -> float:
    """The clear range (m, camera z) whose stopping speed is ``v``."""
    tau = 1.0 / config.policy_frequency_hz
    room = v * tau + v**2 / (2 * config.decel_mps2)
    return room + config.min_gap_m - config.camera_forward_m + 0.5 * config.ego_length_m


def test_stop_reading_keeps_a_speed_it_can_stop_from_within_the_range() -> None:
    one_lane = CautiousRulePolicy(dataclasses.replace(STOP_RULE, lanes_count=1))
    r = _range_for_speed(15.0, STOP_RULE)  # 15 m/s at 5 Hz, b = 5: 3 + 22.5 m of room
    for speed, expected in ((20.0, "SLOWER"), (15.0, "IDLE"), (10.0, "FASTER")):
        obs = _with_clear(_obs([], speed_mps=speed, lane=0, lanes=1), [0, 0, r, 0, 0])
        assert int(one_lane.predict(obs)[0]) == ACTION_INDEX[expected], speed
    # At 1 Hz the reaction takes a whole second: the same range allows less speed.
    one_hz = CautiousRulePolicy(
        dataclasses.replace(STOP_RULE, lanes_count=1, policy_frequency_hz=1)
    )
    obs = _with_clear(_obs([], speed_mps=15.0, lane=0, lanes=1), [0, 0, r, 0, 0])
    assert int(one_hz.predict(obs)[0]) == SLOWER  # 5 (sqrt(1 + 2 * 25.5 / 5) - 1) = 12.2 m/s


def test_stop_reading_does_not_change_into_a_lane_it_could_not_stop_in() -> None:
    rule = CautiousRulePolicy(STOP_RULE)
    lead = {"dx": 25.0}  # brake or change lanes, at 20 m/s
    far = 80.0
    short = _range_for_speed(10.0, STOP_RULE)
    # (LL, L, own, R, RR): the right lane is tried first, then the left.
    both = _with_clear(_obs([lead], speed_mps=20.0), [0, far, far, far, 0])
    assert int(rule.predict(both)[0]) == ACTION_INDEX["LANE_RIGHT"]
    right_short = _with_clear(_obs([lead], speed_mps=20.0), [0, far, far, short, 0])
    assert int(rule.predict(right_short)[0]) == ACTION_INDEX["LANE_LEFT"]
    none = _with_clear(_obs([lead], speed_mps=20.0), [0, short, far, short, 0])
    assert int(rule.predict(none)[0]) == SLOWER


def test_clear_range_rule_needs_the_entry() -> None:
    with pytest.raises(ValueError, match="clear_range"):
        CautiousRulePolicy(CLEAR_RULE).predict(_obs([]))
    with pytest.raises(ConfigError, match="clear_range"):
        CautiousRuleConfig(clear_range=1)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="camera_forward_m"):
        CautiousRuleConfig(camera_forward_m=float("nan"))
    with pytest.raises(
        ConfigError, match=r"clear_range_reading must be one of \('follow', 'stop'\)"
    ):
        CautiousRuleConfig(clear_range_reading="brake")


def test_clear_range_rule_on_the_oracle_env_drives_as_the_plain_rule() -> None:
    # The oracle certifies every lane to the horizon (80 m): read in the observation's units
    # that binds at no speed the ego can reach, so both rules choose the same actions on the
    # env's own observations. Read in the wrong units (or the wrong lanes), it would brake.
    import gymnasium as gym

    from agents.evaluate import run_episode

    actions: dict[bool, list[int]] = {False: [], True: []}
    for on, seen in actions.items():
        env = gym.make("mcff_gym:MCFFDriveOracle-v0", vehicles_count=8, duration_s=20.0)
        policy = CautiousRulePolicy(CautiousRuleConfig(clear_range=on))

        def record(obs: Any, info: Any, action: Any, out: list[int] = seen) -> None:
            out.append(int(action))

        run_episode(env, policy, seed=3, observer=record)
        env.close()
    assert len(actions[True]) > 10
    assert actions[True] == actions[False]
    assert ACTION_INDEX["FASTER"] in actions[True]
