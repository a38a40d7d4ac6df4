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
    STALLED_CLEAR_AHEAD_M,
    STALLED_CLEAR_BEHIND_M,
    Traffic,
    TrafficConfig,
    TrafficState,
    lane_center_y_m,
    stalled_placements,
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
        ("stalled_vehicles", -1),
        ("stalled_vehicles", 11),
        ("stalled_vehicles", True),
        ("stalled_distance_m", (0.0, 100.0)),
        ("stalled_distance_m", (300.0, 100.0)),
        ("stalled_distance_m", (100.0, 2500.0)),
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


def test_stalled_placements_keep_a_free_stretch_of_their_lane():
    rng = np.random.default_rng(0)
    lane_of = rng.integers(3, size=40)
    s_of = rng.uniform(0.0, 800.0, size=40)
    placed = stalled_placements(lane_of, s_of, 50.0, 3, 6, (100.0, 300.0), rng)
    assert len(placed) == 6
    for i, (lane, s) in enumerate(placed):
        assert s >= 150.0
        earlier = [v for k, v in placed[:i] if k == lane]
        for v in [*s_of[lane_of == lane], *earlier]:
            assert not (v + STALLED_CLEAR_BEHIND_M > s and v < s + STALLED_CLEAR_AHEAD_M)
    again = stalled_placements(lane_of, s_of, 50.0, 3, 6, (100.0, 300.0), np.random.default_rng(0))
    assert placed != again  # the generator had moved on: the draws are its own
    first = stalled_placements(lane_of, s_of, 50.0, 3, 6, (100.0, 300.0), np.random.default_rng(1))
    assert first == stalled_placements(
        lane_of, s_of, 50.0, 3, 6, (100.0, 300.0), np.random.default_rng(1)
    )


def test_a_stalled_car_in_a_lane_full_of_traffic_goes_past_its_last_car():
    # A car every 50 m from 0 to 1000 m: no gap is 80 m long, so only past the last one.
    s_of = np.arange(0.0, 1001.0, 50.0)
    placed = stalled_placements(
        np.zeros(len(s_of), dtype=int), s_of, 0.0, 1, 2, (100.0, 500.0), np.random.default_rng(3)
    )
    assert placed == [
        (0, 1000.0 + STALLED_CLEAR_BEHIND_M),
        (0, 1000.0 + 2 * STALLED_CLEAR_BEHIND_M),
    ]
    # An empty lane keeps the draw: the ego's s plus a distance in the range.
    ((lane, s),) = stalled_placements(
        np.zeros(1, dtype=int), np.zeros(1), 0.0, 1, 1, (100.0, 500.0), np.random.default_rng(3)
    )
    assert lane == 0 and 100.0 <= s <= 500.0
    # (v + 80) - 80 < v in floating point for this v: the push must still end past it.
    v = 40.97352393619469
    assert (v + STALLED_CLEAR_BEHIND_M) - STALLED_CLEAR_BEHIND_M < v
    ((_, s),) = stalled_placements(
        np.zeros(1, dtype=int), np.array([v]), 0.0, 1, 1, (40.0, 40.0), np.random.default_rng(0)
    )
    assert s == v + STALLED_CLEAR_BEHIND_M


@pytest.mark.parametrize("backend", ["highway-env", "vector"])
def test_stalled_cars_stand_still_and_the_traffic_does_not_drive_through_them(backend):
    config = TrafficConfig(stalled_vehicles=3, traffic_backend=backend)
    traffic = Traffic(config)
    try:
        for seed in range(4):
            state = traffic.reset(np.random.default_rng(seed))
            assert len(state) == 1 + config.vehicles_count + 3
            stalled = np.arange(len(state))[-3:]
            assert np.all(state.speed_mps[stalled] == 0.0)
            ahead = state.position_m[stalled, 0] - state.position_m[0, 0]
            assert np.all(ahead >= config.stalled_distance_m[0])
            start = state.position_m[stalled].copy()
            for _ in range(20):
                state = traffic.step(LANE_LEFT if state.crashed else IDLE)
                dx = np.abs(state.position_m[:, None, 0] - state.position_m[None, stalled, 0])
                dy = np.abs(state.position_m[:, None, 1] - state.position_m[None, stalled, 1])
                reach_x = (state.length_m[:, None] + state.length_m[None, stalled]) / 2
                reach_y = (state.width_m[:, None] + state.width_m[None, stalled]) / 2
                overlap = (dx < reach_x) & (dy < reach_y)
                overlap[stalled, np.arange(3)] = False
                overlap[0] = False  # the ego checks collisions: it crashes instead
                assert not overlap.any(), (seed, np.argwhere(overlap))
            if not state.crashed:
                np.testing.assert_array_equal(state.position_m[stalled], start)
    finally:
        traffic.close()


def test_no_stalled_cars_leave_the_default_traffic_as_it_was():
    a, b = Traffic(TrafficConfig()), Traffic(TrafficConfig(stalled_distance_m=(10.0, 20.0)))
    try:
        assert states_equal(a.reset(np.random.default_rng(4)), b.reset(np.random.default_rng(4)))
    finally:
        a.close()
        b.close()
