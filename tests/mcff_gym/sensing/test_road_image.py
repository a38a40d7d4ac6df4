"""The closed-form road against TinyRenderer drawing the road's boxes, pixel for pixel."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mcff_gym.sensing.camera import Camera, CameraConfig, intrinsics
from mcff_gym.sensing.rig import RigConfig, world_from_camera
from mcff_gym.sensing.road_image import (
    ASPHALT,
    FACE_NORMALS,
    GROUND,
    MARKING,
    PLUS_Y,
    SKY,
    TOP,
    pixel_rays,
    road_image,
    shade,
    snap,
)
from mcff_gym.world.scene import Scene, SceneConfig, road_boxes, road_layout
from mcff_gym.world.traffic import TrafficState
from mcff_gym.world.vehicle_shape import car_parts

CAR = (4.5, 1.8, 1.5)


def scene_state(ego, cars) -> TrafficState:
    """Ego pose (x, y, yaw) and cars (N, 3) poses, in varied colours."""
    poses = np.vstack([ego, np.reshape(cars, (-1, 3))])
    colors = np.random.default_rng(0).uniform(0.1, 0.9, (len(poses), 3))
    return TrafficState.placed(poses, np.tile(CAR, (len(poses), 1)), colors=colors)


def render_both(state: TrafficState, scene_config: SceneConfig | None = None):
    cfg = scene_config or SceneConfig()
    camera = Camera()
    images = []
    for renderer in ("analytic", "tinyrenderer"):
        with Scene(SceneConfig(**{**cfg.__dict__, "road_renderer": renderer})) as scene:
            scene.sync(state)
            images.append(camera.render(scene, state))
    return images


LAYOUTS = {
    "on a lane, cars ahead": ((500.0, -4.0, 0.0), [(520.0, -4.0, 0.0), (540.0, 0.0, 0.02)]),
    "between lanes, yawed": ((123.4, -2.1, 0.25), [(150.0, -8.0, 0.0), (135.0, -4.0, 0.1)]),
    "yawed the other way": ((77.7, -7.0, -0.3), [(95.0, -4.0, -0.1)]),
    "beside the road, looking across": ((1234.5, 9.0, -0.6), [(1250.0, 0.0, 0.0)]),
    "empty road": ((0.0, 0.0, 0.0), []),
}


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_analytic_road_matches_tinyrenderer(name):
    ego, cars = LAYOUTS[name]
    analytic, reference = render_both(scene_state(ego, cars))
    np.testing.assert_array_equal(analytic.vehicle_id, reference.vehicle_id)
    differ = (analytic.rgb != reference.rgb).any(axis=-1)
    # Equal but for the odd sample on a marking's edge, where float32 and float64 part ways.
    assert differ.sum() <= 10, f"{differ.sum()} pixels differ"
    relative = np.abs(analytic.depth_m - reference.depth_m) / reference.depth_m
    assert np.mean(relative > 1e-3) < 1e-3
    assert np.all(relative[~differ] < 0.02)


def test_every_surface_appears_and_matches_in_a_view_from_the_verge():
    # From beside the road the asphalt's edge face and the markings' sides are seen.
    state = scene_state((60.0, 8.5, -0.9), [])
    analytic, reference = render_both(state)
    cam = Camera()
    layout = road_layout(SceneConfig())
    rgb, _, surface = road_image(
        layout,
        cam.road(SceneConfig())[1],
        pixel_rays(intrinsics(cam.config), cam.config.height_px, cam.config.width_px),
        analytic.world_from_camera,
        snap(60.0, SceneConfig().dash_period_m),
        cam.config.far_m,
    )
    codes = set(np.unique(surface).tolist())
    assert {SKY, GROUND, ASPHALT + TOP, MARKING + TOP, ASPHALT + PLUS_Y} <= codes
    np.testing.assert_array_equal(rgb, analytic.rgb)
    assert ((analytic.rgb != reference.rgb).any(axis=-1)).sum() <= 10


@pytest.mark.parametrize(
    "scene_config",
    [
        SceneConfig(marking_style="solid"),
        SceneConfig(marking_style="none", lanes_count=1),
        SceneConfig(lanes_count=4, shoulder_m=0.0, dash_length_m=6.0, dash_period_m=9.0),
    ],
)
def test_other_layouts_match_tinyrenderer(scene_config):
    state = scene_state((300.0, -3.0, 0.1), [(330.0, -4.0, 0.0)])
    analytic, reference = render_both(state, scene_config)
    assert ((analytic.rgb != reference.rgb).any(axis=-1)).sum() <= 10


def test_shade_reproduces_tinyrenderer_face_colours():
    # Colours read off TinyRenderer frames under the default light.
    cfg = CameraConfig()
    lit = (cfg.light_direction, cfg.ambient, cfg.diffuse, cfg.specular)
    marking = shade(np.array(SceneConfig().marking_rgb), FACE_NORMALS, *lit)
    np.testing.assert_array_equal(marking[TOP], [241, 241, 233])
    np.testing.assert_array_equal(marking[PLUS_Y], [171, 171, 165])
    np.testing.assert_array_equal(marking[1], [145, 145, 140])  # facing -x: no diffuse light
    np.testing.assert_array_equal(
        shade(np.array(SceneConfig().road_rgb), FACE_NORMALS[0], *lit), [75, 75, 80]
    )
    np.testing.assert_array_equal(
        shade(np.array(SceneConfig().ground_rgb), FACE_NORMALS[0], *lit), [83, 113, 62]
    )
    assert shade(np.zeros(3), FACE_NORMALS[0], *lit).tolist() == [0, 0, 0]


@pytest.mark.parametrize("seed", range(3))
def test_shade_matches_tinyrenderer_on_any_colour(seed):
    # A car straight ahead shows its rear face (normal -x) most: shade it in its colour.
    color = np.random.default_rng(seed).uniform(0.0, 1.0, 3)
    state = TrafficState.placed(
        [(0.0, 0.0, 0.0), (8.0, 0.0, 0.0)], [CAR, CAR], colors=np.array([color, color])
    )
    with Scene(SceneConfig()) as scene:
        scene.sync(state)
        image = Camera().render(scene, state)
    pixels = image.rgb[image.vehicle_id == 1]
    values, counts = np.unique(pixels, axis=0, return_counts=True)
    cfg = CameraConfig()
    lit = (cfg.light_direction, cfg.ambient, cfg.diffuse, cfg.specular)
    np.testing.assert_array_equal(values[counts.argmax()], shade(color, FACE_NORMALS[1], *lit))


def test_layout_is_the_geometry_of_the_road_boxes():
    for cfg in (SceneConfig(), SceneConfig(lanes_count=2, marking_style="solid")):
        boxes, _ = road_boxes(cfg)
        layout = road_layout(cfg)
        (ground_c, ground_h), (road_c, road_h) = boxes[0], boxes[1]
        assert road_c[0] - road_h[0] == pytest.approx(layout.x_min)
        assert road_c[0] + road_h[0] == pytest.approx(layout.x_max)
        assert road_c[1] == pytest.approx(layout.asphalt_center_y)
        assert road_h[1] == pytest.approx(layout.asphalt_half_width)
        assert ground_h[1] == pytest.approx(layout.ground_half_width)
        assert ground_c[2] + ground_h[2] == pytest.approx(-layout.ground_drop)
        assert road_c[2] + road_h[2] == pytest.approx(0.0)
        lines = boxes[2:]
        assert set(np.round(lines[:, 0, 1], 9)) == set(
            np.round(layout.solid_y + layout.dashed_y, 9)
        )
        np.testing.assert_allclose(lines[:, 1, 1], layout.marking_half_width)
        np.testing.assert_allclose(lines[:, 0, 2] + lines[:, 1, 2], layout.marking_height)


@settings(max_examples=40, deadline=None)
@given(
    x=st.floats(-1e4, 1e4),
    y=st.floats(-9.0, 1.0),
    yaw=st.floats(-0.5, 0.5),
)
def test_pure_road_image_invariants(x, y, yaw):
    cfg = CameraConfig(width_px=64, height_px=24)
    scene_config = SceneConfig()
    camera = Camera(cfg)
    layout, colors = camera.road(scene_config)
    pose = world_from_camera(np.array([x, y, yaw]), RigConfig())
    rays = pixel_rays(intrinsics(cfg), cfg.height_px, cfg.width_px)
    rgb, depth, surface = road_image(
        layout, colors, rays, pose, snap(x, scene_config.dash_period_m), cfg.far_m
    )
    assert rgb.shape == (24, 64, 3) and rgb.dtype == np.uint8
    assert np.all(np.isfinite(depth)) and np.all(depth > 0) and np.all(depth <= cfg.far_m)
    # Everything above the horizon is sky at the far plane; every colour is its code's.
    upward = np.arange(24) <= intrinsics(cfg)[1, 2]
    assert np.all(surface[upward] == SKY) and np.all(depth[upward] == cfg.far_m)
    np.testing.assert_array_equal(rgb, colors.table()[surface])
    # On the asphalt and looking along it, the bottom row's centre (about 5 m ahead)
    # sees asphalt or paint, not ground or sky.
    if abs(yaw) < 0.1 and abs(y - layout.asphalt_center_y) < layout.asphalt_half_width - 1.0:
        assert surface[-1, 32] not in (GROUND, SKY)


def test_analytic_scene_draws_no_road_bodies():
    with Scene(SceneConfig(road_renderer="tinyrenderer")) as reference:
        with Scene(SceneConfig()) as analytic:
            assert len(analytic.road_body_uids) == 1  # the LiDAR's collision slab
            assert len(reference.road_body_uids) > 1


def test_bad_road_renderer_names_the_field():
    with pytest.raises(ValueError, match="road_renderer"):
        SceneConfig(road_renderer="opengl")


def test_cars_are_still_tinyrenderer_pixels():
    # A car filling the view: the composite shows TinyRenderer's car, not road.
    state = scene_state((0.0, 0.0, 0.0), [(6.0, 0.0, 0.0)])
    analytic, reference = render_both(state)
    car = reference.vehicle_id == 1
    assert car.sum() > 1000
    np.testing.assert_array_equal(analytic.rgb[car], reference.rgb[car])
    assert len(car_parts(*CAR)) > 1
