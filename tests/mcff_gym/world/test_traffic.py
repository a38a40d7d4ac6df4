"""Traffic: highway-env's dynamics through the wrapper, in the world frame."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from highway_env.road.lane import StraightLane

from mcff_gym.observation import MAX_SPEED_MPS
from mcff_gym.world.traffic import (
    LANE_WIDTH_M,
    MAX_TARGET_SPEED_MPS,
    Traffic,
    TrafficConfig,
    TrafficState,
    lane_center_y_m,
)

LANE_LEFT, IDLE, LANE_RIGHT = 0, 1, 2


def states_equal(a, b) -> bool:
    return all(
        np.array_equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
    )


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("lanes_count", 0),
        ("vehicles_count", -1),
        ("vehicles_density", 0.0),
        ("duration_s", -5.0),
        ("policy_frequency_hz", 0),
        ("simulation_frequency_hz", 7),  # not a multiple of policy_frequency_hz=2 below
        ("action_type", "joystick"),
        ("vehicle_length_m", (4.0, 3.0)),
        ("vehicle_width_m", (-1.0, 2.0)),
        ("vehicle_height_m", (1.0, 9.0)),
        ("initial_lane_id", 3),
        ("target_speeds_mps", (20.0, 20.0, 30.0)),
        ("target_speeds_mps", (-5.0, 30.0)),
        ("target_speeds_mps", (20.0, 45.0)),
        ("target_speeds_mps", ()),
    ],
)
def test_bad_config_names_the_field(field, value):
    kwargs = {"policy_frequency_hz": 2, "simulation_frequency_hz": 10, field: value}
    with pytest.raises(ValueError, match=field):
        TrafficConfig(**kwargs)


def test_lane_width_matches_highway_env():
    assert LANE_WIDTH_M == StraightLane.DEFAULT_WIDTH


def test_ego_alone_at_constant_speed_covers_speed_times_dt():
    cfg = TrafficConfig(vehicles_count=0, simulation_frequency_hz=10, policy_frequency_hz=2)
    traffic = Traffic(cfg)
    state = traffic.reset(np.random.default_rng(0))
    assert len(state) == 1 and state.ids.tolist() == [0]
    for _ in range(6):
        new = traffic.step(IDLE)
        dt = 1.0 / cfg.policy_frequency_hz
        # highway-env starts the ego at 25 m/s, its IDLE target speed, straight on its lane.
        assert new.speed_mps[0] == pytest.approx(25.0)
        np.testing.assert_allclose(
            new.position_m[0] - state.position_m[0], [25.0 * dt, 0.0], atol=1e-9
        )
        assert new.time_s == pytest.approx(state.time_s + dt)
        state = new
    assert state.heading_rad[0] == pytest.approx(0.0)
    assert state.position_m[0, 1] == pytest.approx(lane_center_y_m(state.lane_index[0]))


def test_slower_reaches_the_lowest_target_speed():
    SLOWER = 4
    for speeds, floor in (((20.0, 25.0, 30.0), 20.0), ((10.0, 15.0, 20.0, 25.0, 30.0), 10.0)):
        traffic = Traffic(TrafficConfig(vehicles_count=0, target_speeds_mps=speeds))
        traffic.reset(np.random.default_rng(0))
        for _ in range(8):
            state = traffic.step(SLOWER)
        # highway-env's speed controller closes in on the target exponentially.
        assert state.speed_mps[0] == pytest.approx(floor, abs=0.5)
    assert MAX_TARGET_SPEED_MPS == MAX_SPEED_MPS  # the observation's scale bounds the speeds


def test_lane_change_to_the_left_moves_to_plus_y():
    cfg = TrafficConfig(
        vehicles_count=0, initial_lane_id=1, simulation_frequency_hz=15, policy_frequency_hz=5
    )
    traffic = Traffic(cfg)
    start = traffic.reset(np.random.default_rng(0))
    assert start.lane_index[0] == 1
    assert start.position_m[0, 1] == pytest.approx(-LANE_WIDTH_M)
    mid = traffic.step(LANE_LEFT)
    # Turning left is counter-clockwise: positive yaw while moving to +y.
    assert mid.heading_rad[0] > 0 and mid.position_m[0, 1] > start.position_m[0, 1]
    state = mid
    for _ in range(20):
        state = traffic.step(IDLE)
    assert state.lane_index[0] == 0
    assert state.position_m[0, 1] == pytest.approx(0.0, abs=0.05)
    for _ in range(2):
        state = traffic.step(LANE_RIGHT)
    for _ in range(20):
        state = traffic.step(IDLE)
    assert state.position_m[0, 1] == pytest.approx(-2 * LANE_WIDTH_M, abs=0.05)


def test_continuous_positive_steering_turns_left():
    traffic = Traffic(TrafficConfig(vehicles_count=0, action_type="continuous"))
    start = traffic.reset(np.random.default_rng(0))
    assert traffic.action_space.shape == (2,)
    state = traffic.step(np.array([0.0, 0.2]))
    assert state.heading_rad[0] > 0 and state.position_m[0, 1] > start.position_m[0, 1]
    with pytest.raises(ValueError, match="action"):
        traffic.step(np.array([0.0, 2.0]))


def test_same_seed_same_states_and_different_seed_differs():
    cfg = TrafficConfig(vehicles_count=8)
    runs = []
    for seed in (5, 5, 6):
        traffic = Traffic(cfg)
        states = [traffic.reset(np.random.default_rng(seed))]
        states += [traffic.step(a) for a in (IDLE, 3, LANE_LEFT, IDLE, 4)]
        runs.append(states)
        traffic.close()
    assert all(states_equal(a, b) for a, b in zip(runs[0], runs[1], strict=True))
    assert not states_equal(runs[0][0], runs[2][0])
    # Resetting one Traffic with the same seed replays the episode too.
    traffic = Traffic(cfg)
    first = traffic.reset(np.random.default_rng(5))
    traffic.step(IDLE)
    assert states_equal(traffic.reset(np.random.default_rng(5)), first)


def test_state_contents_and_sizes_reach_highway_env():
    cfg = TrafficConfig(vehicles_count=10)
    traffic = Traffic(cfg)
    state = traffic.reset(np.random.default_rng(3))
    n = len(state)
    assert n == 11 and state.ids.tolist() == list(range(n))
    for name, (lo, hi) in (
        ("length_m", cfg.vehicle_length_m),
        ("width_m", cfg.vehicle_width_m),
        ("height_m", cfg.vehicle_height_m),
    ):
        values = getattr(state, name)
        assert values.shape == (n,) and np.all((values >= lo) & (values <= hi))
        assert np.unique(values).size == n  # drawn per vehicle
    assert state.color_rgb.shape == (n, 3) and np.all(
        (state.color_rgb >= 0) & (state.color_rgb <= 1)
    )
    assert state.position_m.shape == (n, 2) and state.ids.dtype == np.int64
    # highway-env's collision geometry uses the same sizes.
    env = traffic._env
    vehicles = [env.vehicle, *(v for v in env.road.vehicles if v is not env.vehicle)]
    np.testing.assert_array_equal([v.LENGTH for v in vehicles], state.length_m)
    np.testing.assert_array_equal([v.WIDTH for v in vehicles], state.width_m)
    polygon = vehicles[1].polygon()[:4]
    sides = np.linalg.norm(np.diff(polygon, axis=0), axis=1)
    np.testing.assert_allclose(sorted(sides)[::2], sorted([state.width_m[1], state.length_m[1]]))
    # Lanes: y = -4 k for highway-env lane k.
    np.testing.assert_allclose(state.position_m[:, 1], lane_center_y_m(state.lane_index), atol=1e-9)
    # Ids stay attached to the same vehicles while they move.
    later = traffic.step(IDLE)
    np.testing.assert_array_equal(later.ids, state.ids)
    np.testing.assert_array_equal(later.length_m, state.length_m)
    assert np.all(later.position_m[:, 0] > state.position_m[:, 0])


def test_bad_actions_and_order_of_calls():
    traffic = Traffic(TrafficConfig(vehicles_count=0))
    with pytest.raises(RuntimeError, match="reset"):
        traffic.step(IDLE)
    traffic.reset(np.random.default_rng(0))
    with pytest.raises(ValueError, match="action"):
        traffic.step(7)
    with pytest.raises(TypeError, match="Generator"):
        traffic.reset(0)  # type: ignore[arg-type]
    assert traffic.action_labels is not None and traffic.action_labels[LANE_LEFT] == "LANE_LEFT"


def test_placed_state_keeps_the_given_layout_and_rejects_bad_sizes() -> None:
    poses = [[0.0, 0.0, 0.0], [12.0, -4.0, 0.1]]
    state = TrafficState.placed(poses, [[4.5, 1.8, 1.5], [4.0, 1.7, 1.4]], ids=[0, 7])
    np.testing.assert_array_equal(state.ego_pose, [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(state.ids, [0, 7])
    np.testing.assert_allclose(state.heading_rad, [0.0, 0.1])
    np.testing.assert_allclose(state.length_m, [4.5, 4.0])
    assert len(state) == 2 and not state.crashed and (state.speed_mps == 0).all()
    with pytest.raises(ValueError, match="sizes"):
        TrafficState.placed(poses, [[4.5, 1.8, 1.5]])
    with pytest.raises(ValueError, match="positive"):
        TrafficState.placed(poses, [[4.5, 1.8, 1.5], [4.0, 0.0, 1.4]])


@pytest.mark.parametrize("backend", ["vector", "highway-env"])
def test_reset_without_highway_envs_observation_is_its_own_reset(backend):
    """The wrapper skips the observation highway-env computes at reset; the scene, the
    generator and every later step are those of highway-env's own ``env.reset``."""
    cfg = TrafficConfig(traffic_backend=backend, vehicles_count=12)
    ours, reference = Traffic(cfg), Traffic(cfg)
    reference._reset_highway_env = lambda seed: reference._env.reset(seed=seed)
    try:
        for seed in range(3):
            rng_a, rng_b = np.random.default_rng(seed), np.random.default_rng(seed)
            assert states_equal(ours.reset(rng_a), reference.reset(rng_b))
            for action in [1, 3, 0, 1, 4, 2, 1, 1]:
                assert states_equal(ours.step(action), reference.step(action))
            assert rng_a.integers(1 << 30) == rng_b.integers(1 << 30)
    finally:
        ours.close()
        reference.close()
