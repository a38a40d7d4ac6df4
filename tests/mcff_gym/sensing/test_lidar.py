"""LiDAR: ray pattern, and scans against the analytic geometry of the scene.

Every scan test runs with both casters; the last ones compare them ray for ray.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mcff_gym.sensing.lidar import (
    CASTERS,
    RAY_BATCH_SIZE,
    Lidar,
    LidarConfig,
    ray_beams,
    ray_directions,
)
from mcff_gym.sensing.rig import RigConfig, rigid_inverse, world_from_ego
from mcff_gym.world.scene import Scene
from mcff_gym.world.traffic import TrafficState
from mcff_gym.world.vehicle_shape import bounding_box, car_parts


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("beams", 0),
        ("azimuth_steps", -5),
        ("beams", 2.5),
        ("horizontal_fov_deg", 0.0),
        ("horizontal_fov_deg", 361.0),
        ("elevation_min_deg", 5.0),
        ("elevation_max_deg", 95.0),
        ("range_m", -1.0),
        ("num_threads", -1),
        ("vehicle_reflectivity", 1.5),
        ("range_attenuation_per_m", -0.1),
        ("caster", "embree"),
    ],
)
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        LidarConfig(**{field: value})


@settings(max_examples=30, deadline=None)
@given(
    beams=st.integers(1, 70),
    steps=st.integers(1, 400),
    fov=st.floats(1.0, 360.0),
    top=st.floats(-30.0, 30.0),
    spread=st.floats(0.0, 40.0),
)
def test_ray_pattern(beams, steps, fov, top, spread):
    cfg = LidarConfig(
        beams=beams,
        azimuth_steps=steps,
        horizontal_fov_deg=fov,
        elevation_max_deg=top,
        elevation_min_deg=top - spread,
    )
    dirs = ray_directions(cfg)
    assert dirs.shape == (beams * steps, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, rtol=1e-12)
    grid = dirs.reshape(beams, steps, 3)
    elevation = np.degrees(np.arcsin(grid[..., 2]))
    np.testing.assert_allclose(elevation[0], top, atol=1e-9)
    if beams > 1:
        np.testing.assert_allclose(elevation[-1], top - spread, atol=1e-9)
    azimuth = np.degrees(np.arctan2(grid[0, :, 1], grid[0, :, 0]))
    # Bins of equal width centred on +x, swept from left to right.
    step = fov / steps
    expected = fov / 2 - step * (np.arange(steps) + 0.5)
    np.testing.assert_allclose(np.cos(np.radians(azimuth - expected)), 1.0, atol=1e-9)
    np.testing.assert_array_equal(ray_beams(cfg), np.repeat(np.arange(beams), steps))


def _ground_hits_expected(cfg: LidarConfig, height: float) -> int:
    dirs = ray_directions(cfg)
    down = dirs[:, 2] < 0
    return int(np.sum(down & (height / -np.where(down, dirs[:, 2], -1.0) <= cfg.range_m)))


@pytest.fixture(params=CASTERS)
def caster(request) -> str:
    return request.param


def test_empty_road_every_ray_hits_the_plane_or_nothing_across_chunks(caster):
    # 64 x 300 = 19,200 rays: two pybullet batches.
    cfg = LidarConfig(azimuth_steps=300, elevation_max_deg=5.0, range_m=30.0, caster=caster)
    assert cfg.rays > RAY_BATCH_SIZE
    rig = RigConfig()
    state = TrafficState.placed([(50.0, -4.0, 0.3)], [(4.0, 1.7, 1.5)])
    with Scene() as scene:
        scene.sync(state)
        scan = Lidar(cfg, rig).scan(scene, state)
    height = rig.lidar_position_m[2]
    assert len(scan) == _ground_hits_expected(cfg, height)
    assert np.all(scan.vehicle_id == -1)
    pts = scan.points[:, :3].astype(np.float64)
    # Ground in the LiDAR frame is z = -height (the LiDAR frame is level).
    np.testing.assert_allclose(pts[:, 2], -height, atol=1e-3)
    # Each point lies on its own ring's elevation; the range on that ray.
    dirs = ray_directions(cfg).reshape(cfg.beams, cfg.azimuth_steps, 3)[:, 0]
    np.testing.assert_allclose(
        pts[:, 2] / np.linalg.norm(pts, axis=1), dirs[scan.beam, 2], atol=1e-4
    )
    # Ground intensity: reflectivity * |cos incidence| * exp(-a r), incidence on +z.
    r = np.linalg.norm(pts, axis=1)
    expected = cfg.ground_reflectivity * height / r * np.exp(-cfg.range_attenuation_per_m * r)
    np.testing.assert_allclose(scan.points[:, 3], expected, atol=1e-4)
    assert scan.points.dtype == np.float32 and scan.beam.dtype == np.int16


def test_rays_that_reach_nothing_give_no_points(caster):
    cfg = LidarConfig(beams=4, elevation_max_deg=10.0, elevation_min_deg=1.0, caster=caster)
    state = TrafficState.placed([(0.0, 0.0, 0.0)], [(4.0, 1.7, 1.5)])
    with Scene() as scene:
        scene.sync(state)
        scan = Lidar(cfg).scan(scene, state)
    assert scan.points.shape == (0, 4) and scan.vehicle_id.shape == (0,)


@pytest.mark.parametrize("car_pose", [(214.0, -2.0, 0.3), (205.0, -8.0, -1.2), (190.0, 1.0, 2.8)])
def test_vehicle_hits_lie_in_the_box_and_span_it(car_pose, caster):
    ego_pose = (200.0, -4.0, 0.1)
    car_size = (4.4, 1.8, 1.55)
    rig = RigConfig()
    cfg = LidarConfig.dense(azimuth_steps=2048, caster=caster)
    state = TrafficState.placed([ego_pose, car_pose], [(4.0, 1.7, 1.5), car_size], ids=[0, 3])
    with Scene() as scene:
        scene.sync(state)
        scan = Lidar(cfg, rig).scan(scene, state)
    assert set(np.unique(scan.vehicle_id).tolist()) == {-1, 3}
    world = scan.points[:, :3].astype(np.float64) @ scan.world_from_lidar[:3, :3].T
    world += scan.world_from_lidar[:3, 3]
    car_from_world = rigid_inverse(world_from_ego(np.asarray(car_pose)))
    on_car = scan.vehicle_id == 3
    local = world[on_car] @ car_from_world[:3, :3].T + car_from_world[:3, 3]
    lo, hi = bounding_box(car_parts(*car_size))
    np.testing.assert_allclose(lo, [-2.2, -0.9, 0.0])
    assert np.all((local >= lo - 0.05) & (local <= hi + 0.05))
    # The visible faces are covered: the hits span the box along every axis
    # (at least its length or width, whichever faces the sensor, and height).
    span = local.max(axis=0) - local.min(axis=0)
    size = hi - lo
    assert max(span[0] / size[0], span[1] / size[1]) > 0.9
    assert span[2] / size[2] > 0.8
    # Everything else is ground at world z = 0.
    np.testing.assert_allclose(world[~on_car, 2], 0.0, atol=1e-3)
    # Vehicle intensity stays in [0, reflectivity].
    assert np.all((scan.points[on_car, 3] >= 0) & (scan.points[on_car, 3] <= 0.7 + 1e-6))


def test_car_is_hit_in_front_and_points_are_within_range(caster):
    ego_pose = (0.0, 0.0, 0.0)
    state = TrafficState.placed([ego_pose, (12.0, 0.0, 0.0)], [(4.0, 1.7, 1.5), (4.0, 1.8, 1.5)])
    cfg = LidarConfig(caster=caster)
    with Scene() as scene:
        scene.sync(state)
        scan = Lidar(cfg).scan(scene, state)
    on_car = scan.vehicle_id == 1
    # The rear face is at x = 12 - 2 = 10 m; the LiDAR sits at x = 0.
    assert np.min(scan.points[on_car, 0]) == pytest.approx(10.0, abs=1e-3)
    assert np.all(np.linalg.norm(scan.points[:, :3], axis=1) <= cfg.range_m + 1e-3)


def _traffic_states(seed: int, steps: int) -> list[TrafficState]:
    from mcff_gym.world.traffic import Traffic, TrafficConfig

    traffic = Traffic(TrafficConfig(vehicles_count=30))
    states = [traffic.reset(np.random.default_rng(seed))]
    for k in range(steps):
        states.append(traffic.step(k % 5))
    traffic.close()
    return states


def test_analytic_caster_matches_pybullet_ray_for_ray():
    # Same geometry, two casters. Bullet's GJK ray test has a tolerance on
    # boxes (and rounds their edges by its collision margin), so a few % of
    # the car hits differ by up to a few mm, a handful of grazing rays differ
    # in what they hit, and the normals at edges differ; the ground agrees exactly.
    cfg = LidarConfig.dense(azimuth_steps=512)
    analytic = Lidar(cfg)
    reference = Lidar(dataclasses.replace(cfg, caster="pybullet"))
    rays = same_target = 0
    ground_gap, car_gap = [], []
    with Scene() as scene:
        for state in _traffic_states(seed=4, steps=6):
            scene.sync(state)
            pose = np.array([state.position_m[0, 0], state.position_m[0, 1], state.heading_rad[0]])
            transform, ray_from, ray_to = analytic.rays_world(pose)
            va, ra, _ = analytic._cast_analytic(state, transform)
            vb, rb, _ = reference._cast_pybullet(scene, ray_from, ray_to)
            rays += len(va)
            same_target += int(np.sum(va == vb))
            agree = va == vb
            ground_gap.append(np.abs(ra - rb)[agree & (va == -1)])
            car_gap.append(np.abs(ra - rb)[agree & (va >= 0)])
    ground, car = np.concatenate(ground_gap), np.concatenate(car_gap)
    assert len(car) > 2000  # the scenes do contain cars
    assert same_target / rays > 0.9995
    assert ground.max() < 1e-6
    assert np.percentile(car, 90) < 1e-6
    assert np.percentile(car, 99.9) < 0.03
