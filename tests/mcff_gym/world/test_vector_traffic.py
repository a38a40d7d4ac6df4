"""The vector traffic backend against highway-env's own step and functions."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from highway_env import utils
from highway_env.vehicle.objects import Obstacle

from detector.errors import ConfigError
from mcff_gym.world.traffic import Traffic, TrafficConfig
from mcff_gym.world.vector_traffic import VectorTraffic

ROOT = Path(__file__).resolve().parents[3]
SCRIPT = ROOT / "bench" / "traffic_parity.py"


def episode(config: TrafficConfig, seed: int, actions: list) -> list:
    traffic = Traffic(config)
    try:
        states = [traffic.reset(np.random.default_rng(seed))]
        states += [traffic.step(a) for a in actions]
    finally:
        traffic.close()
    return states


def assert_same_episode(a: list, b: list) -> None:
    for k, (x, y) in enumerate(zip(a, b, strict=True)):
        assert np.array_equal(x.ids, y.ids), k
        np.testing.assert_allclose(x.position_m, y.position_m, rtol=0, atol=0.01, err_msg=str(k))
        np.testing.assert_allclose(x.speed_mps, y.speed_mps, rtol=0, atol=0.01, err_msg=str(k))
        np.testing.assert_allclose(x.heading_rad, y.heading_rad, rtol=0, atol=1e-6)
        assert np.array_equal(x.lane_index, y.lane_index), k
        assert (x.crashed, x.on_road, x.time_s) == (y.crashed, y.on_road, y.time_s), k
        for name in ("length_m", "width_m", "height_m", "color_rgb"):
            assert np.array_equal(getattr(x, name), getattr(y, name))


def test_backend_is_validated():
    with pytest.raises(ConfigError, match="traffic_backend"):
        TrafficConfig(traffic_backend="numba")
    assert TrafficConfig().traffic_backend == "highway-env"


@pytest.mark.parametrize("seed", range(10))
def test_discrete_episodes_agree_with_highway_env(seed):
    actions = [int(a) for a in np.random.default_rng([seed, 1]).integers(5, size=8)]
    ref = episode(TrafficConfig(), seed, actions)
    new = episode(TrafficConfig(traffic_backend="vector"), seed, actions)
    # Same initial state field for field (highway-env builds both).
    assert all(
        np.array_equal(getattr(ref[0], f.name), getattr(new[0], f.name))
        for f in dataclasses.fields(ref[0])
    )
    assert_same_episode(ref, new)


@pytest.mark.parametrize(
    "config",
    [
        TrafficConfig(action_type="continuous", vehicles_count=12),
        TrafficConfig(others_check_collisions=True, vehicles_count=25, vehicles_density=2.0),
        TrafficConfig(lanes_count=4, simulation_frequency_hz=10, policy_frequency_hz=2),
        TrafficConfig(stalled_vehicles=3, stalled_distance_m=(100.0, 200.0)),
        TrafficConfig(stalled_vehicles=2, others_check_collisions=True),
    ],
    ids=["continuous", "all-pairs-collisions", "4-lanes-10hz", "stalled", "stalled-all-pairs"],
)
def test_other_configurations_agree(config):
    rng = np.random.default_rng(7)
    if config.action_type == "continuous":
        actions = list(rng.uniform(-1, 1, size=(8, 2)).astype(np.float32))
    else:
        actions = [int(a) for a in rng.integers(5, size=8)]
    ref = episode(config, 3, actions)
    new = episode(dataclasses.replace(config, traffic_backend="vector"), 3, actions)
    assert_same_episode(ref, new)


@pytest.fixture
def reset_traffic():
    traffic = Traffic(TrafficConfig())
    state = traffic.reset(np.random.default_rng(11))
    yield traffic, state
    traffic.close()


def vector_of(traffic: Traffic, state) -> VectorTraffic:
    return VectorTraffic.from_highway_env(traffic._env, state.ids, state.height_m, state.color_rgb)


def test_neighbours_match_road_neighbour_vehicles_with_ties_and_margins(reset_traffic):
    traffic, state = reset_traffic
    env = traffic._env
    rng = np.random.default_rng(5)
    vehicles = env.road.vehicles
    # Few distinct x (many exact ties) and y around the 1 m on-lane margins
    # (lanes 4 m wide, centred at 0, 4, 8 in highway-env's frame).
    xs = rng.choice([100.0, 110.0, 117.5, 130.0], size=len(vehicles))
    ys = rng.choice([0.0, 2.9, 3.0, 3.1, 4.0, 5.0, 6.5, 8.0, 11.0, -3.0], size=len(vehicles))
    for v, x, y in zip(vehicles, xs, ys, strict=True):
        v.position = np.array([x, y])
        v.on_state_update()
    vector = vector_of(traffic, state)
    front, rear = vector._neighbours()
    index = {id(v): k for k, v in enumerate(vehicles)}
    for k, v in enumerate(vehicles):
        for lane in range(3):
            f, r = env.road.neighbour_vehicles(v, ("0", "1", lane))
            assert front[k, lane] == (index[id(f)] if f is not None else -1), (k, lane)
            assert rear[k, lane] == (index[id(r)] if r is not None else -1), (k, lane)


def test_idm_acceleration_matches_idm_vehicle(reset_traffic):
    traffic, state = reset_traffic
    vehicles = traffic._env.road.vehicles
    rng = np.random.default_rng(2)
    # Off their target speeds (at reset they drive at it, where DELTA has no effect).
    for v in vehicles:
        v.speed = rng.uniform(15.0, 35.0)
        v.heading = rng.uniform(-0.1, 0.1)
    vector = vector_of(traffic, state)
    vector._prepare()
    n = len(vehicles)
    decider = rng.integers(1, n, size=60)
    ego = rng.integers(-1, n, size=60)
    front = rng.integers(-1, n, size=60)
    got = vector._idm_acceleration(decider, ego, front)
    for k in range(60):
        want = vehicles[decider[k]].acceleration(
            ego_vehicle=vehicles[ego[k]] if ego[k] >= 0 else None,
            front_vehicle=vehicles[front[k]] if front[k] >= 0 else None,
        )
        assert got[k] == pytest.approx(want, rel=1e-12, abs=1e-12), k


def test_separating_axes_match_highway_env(reset_traffic):
    traffic, state = reset_traffic
    vehicles = traffic._env.road.vehicles
    rng = np.random.default_rng(4)
    dt = 0.2
    i, j = np.zeros(len(vehicles) - 1, dtype=int), np.arange(1, len(vehicles))
    for _ in range(20):
        # Rotated cars within a few metres of the ego, some touching, some not.
        for v in vehicles:
            v.position = rng.uniform([-4.0, -3.0], [4.0, 3.0])
            v.heading = rng.uniform(-0.6, 0.6)
            v.speed = rng.uniform(0.0, 30.0)
        vector = vector_of(traffic, state)
        intersecting, will, translation = vector._separating_axes(i, j, dt)
        assert translation.shape == (int(will.sum()), 2)  # one row per pair that will intersect
        rows = np.cumsum(will) - 1
        for k, other in enumerate(vehicles[1:]):
            a, b = vehicles[0], other
            want = utils.are_polygons_intersecting(
                a.polygon(), b.polygon(), a.velocity * dt, b.velocity * dt
            )
            assert (intersecting[k], will[k]) == want[:2]
            if want[1]:
                np.testing.assert_allclose(translation[rows[k]], want[2], atol=1e-12)


def test_unsupported_roads_are_refused(reset_traffic):
    traffic, state = reset_traffic
    env = traffic._env
    env.road.objects.append(Obstacle(env.road, [50.0, 0.0]))
    with pytest.raises(ConfigError, match="road objects"):
        vector_of(traffic, state)


def test_parity_script_runs_at_a_tiny_size(tmp_path):
    out = tmp_path / "parity.json"
    cmd = [sys.executable, str(SCRIPT), "--episodes", "2", "--steps", "3"]
    cmd += ["--timing-episodes", "1", "--timing-steps", "2", "--json", str(out)]
    # The script imports this checkout's packages, wherever pytest runs from.
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
    result = json.loads(out.read_text())
    assert len(result["episode_rows"]) == 2
    assert result["parity_all"]["passed"] == 1.0
    assert set(result["statistics"]) == {
        "crashed",
        "ego_mean_speed_mps",
        "ego_lane_changes",
        "other_lane_changes",
    }
    timing = result["timing"]
    assert timing["highway-env"]["steps"] == timing["vector"]["steps"] == 2
