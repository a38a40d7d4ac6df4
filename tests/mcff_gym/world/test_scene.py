"""The car shape and the pybullet scene: geometry, lifetime, memory, isolation."""

from __future__ import annotations

import numpy as np
import pybullet
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mcff_gym.world.scene import Scene, SceneConfig, road_boxes, yaw_quaternions
from mcff_gym.world.traffic import TrafficState
from mcff_gym.world.vehicle_shape import PART_NAMES, bounding_box, car_parts


def random_state(rng: np.random.Generator, n: int, first_id: int = 0) -> TrafficState:
    poses = np.column_stack(
        [rng.uniform(0, 200, n), rng.uniform(-10, 2, n), rng.uniform(-np.pi, np.pi, n)]
    )
    sizes = np.column_stack(
        [rng.uniform(3.5, 5, n), rng.uniform(1.5, 2, n), rng.uniform(1.4, 1.8, n)]
    )
    return TrafficState.placed(
        poses, sizes, ids=first_id + np.arange(n), colors=rng.uniform(0, 1, (n, 3))
    )


def rss_mib() -> float:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS in /proc/self/status")


# -- car shape -------------------------------------------------------------------------
@settings(max_examples=50, deadline=None)
@given(length=st.floats(0.5, 20.0), width=st.floats(0.3, 5.0), height=st.floats(0.3, 5.0))
def test_car_parts_tight_box_is_the_size(length, width, height):
    parts = car_parts(length, width, height)
    assert parts.shape == (len(PART_NAMES), 2, 3)
    assert np.all(parts[:, 1] > 0)
    lo, hi = bounding_box(parts)
    np.testing.assert_allclose(lo, [-length / 2, -width / 2, 0.0], atol=1e-12)
    np.testing.assert_allclose(hi, [length / 2, width / 2, height], atol=1e-12)
    wheels = parts[2:]
    # Wheels touch the ground; the body is off the ground, the cabin on the roof.
    np.testing.assert_allclose(wheels[:, 0, 2] - wheels[:, 1, 2], 0.0, atol=1e-12)
    body, cabin = parts[0], parts[1]
    assert body[0, 2] - body[1, 2] > 0
    assert cabin[0, 2] + cabin[1, 2] == pytest.approx(height)
    assert cabin[1, 1] < body[1, 1]


def test_car_parts_broadcast_and_reject_bad_sizes():
    parts = car_parts(np.array([4.0, 4.5]), 1.8, np.array([[1.4], [1.6]]))
    assert parts.shape == (2, 2, len(PART_NAMES), 2, 3)
    np.testing.assert_allclose(parts[1, 0], car_parts(4.0, 1.8, 1.6))
    for bad in ({"length_m": 0.0}, {"width_m": -1.0}, {"height_m": np.nan}):
        sizes = {"length_m": 4.0, "width_m": 1.8, "height_m": 1.5, **bad}
        with pytest.raises(ValueError, match=next(iter(bad))):
            car_parts(**sizes)


def test_yaw_quaternions_rotate_about_z():
    q = yaw_quaternions(np.array([0.0, np.pi / 2, -1.0]))
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0)
    for quat, yaw in zip(q, [0.0, np.pi / 2, -1.0], strict=True):
        matrix = np.array(pybullet.getMatrixFromQuaternion(quat.tolist())).reshape(3, 3)
        np.testing.assert_allclose(matrix[:2, 0], [np.cos(yaw), np.sin(yaw)], atol=1e-12)


# -- configuration -----------------------------------------------------------------------
@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("lanes_count", 0),
        ("lane_width_m", -4.0),
        ("road_ahead_m", 0.0),
        ("marking_style", "zigzag"),
        ("dash_length_m", 20.0),
        ("road_rgb", (0.0, 2.0, 0.0)),
        ("max_bodies_per_world", 0),
    ],
)
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        SceneConfig(**{field: value})


def test_road_boxes_place_lines_at_lane_edges():
    cfg = SceneConfig(lanes_count=3, lane_width_m=4.0, marking_style="solid")
    boxes, rgb = road_boxes(cfg)
    lines = boxes[2:]
    # Edges at y = 2 and y = -10, separators at -2 and -6 (lane k centred at -4 k).
    np.testing.assert_allclose(sorted(lines[:, 0, 1]), [-10.0, -6.0, -2.0, 2.0])
    np.testing.assert_allclose(rgb[2:], np.broadcast_to(cfg.marking_rgb, (4, 3)))
    dashed = road_boxes(SceneConfig(marking_style="dashed"))[0][4:]
    assert np.all(dashed[:, 1, 0] == pytest.approx(1.5))


# -- bodies, lookup, lifetime ------------------------------------------------------------
def test_sync_creates_moves_and_removes_bodies():
    rng = np.random.default_rng(0)
    state = random_state(rng, 6)
    with Scene() as scene:
        scene.sync(state)
        np.testing.assert_array_equal(scene.vehicle_ids, state.ids[1:])
        for row in range(1, 6):
            uid = scene.body_of_vehicle(int(state.ids[row]))
            assert uid is not None and scene.vehicle_id_of_body(uid) == state.ids[row]
            pos, quat = pybullet.getBasePositionAndOrientation(uid, physicsClientId=scene.client_id)
            np.testing.assert_allclose(pos, [*state.position_m[row], 0.0], atol=1e-9)
            np.testing.assert_allclose(
                np.abs(np.dot(quat, yaw_quaternions(state.heading_rad[row]))), 1.0, atol=1e-9
            )
        # The ego has no body: the sensors sit inside it.
        assert scene.body_of_vehicle(int(state.ids[0])) is None
        uids = np.array([scene.body_of_vehicle(int(i)) for i in state.ids[1:]])
        np.testing.assert_array_equal(scene.vehicle_ids_of_bodies(uids), state.ids[1:])
        np.testing.assert_array_equal(
            scene.vehicle_ids_of_bodies(np.array([[-1, 0], [10_000, -7]])), [[-1, -1], [-1, -1]]
        )
        # Vehicle 3 leaves: its body goes, the others stay put.
        keep = np.array([0, 1, 2, 4, 5])
        smaller = TrafficState.placed(
            np.column_stack([state.position_m, state.heading_rad])[keep],
            np.column_stack([state.length_m, state.width_m, state.height_m])[keep],
            ids=state.ids[keep],
            colors=state.color_rgb[keep],
        )
        gone = scene.body_of_vehicle(3)
        kept = scene.body_of_vehicle(4)
        scene.sync(smaller)
        assert scene.body_of_vehicle(3) is None and scene.vehicle_id_of_body(gone) == -1
        assert scene.body_of_vehicle(4) == kept
        assert pybullet.getNumBodies(physicsClientId=scene.client_id) == len(smaller) - 1 + len(
            scene.road_body_uids
        )


def test_ray_hits_the_synced_car_at_its_pose():
    state = TrafficState.placed(
        [(0.0, 0.0, 0.0), (20.0, 0.0, 0.0)], [(4.0, 1.7, 1.5), (4.0, 1.8, 1.5)]
    )
    with Scene() as scene:
        scene.sync(state)
        (hit,) = pybullet.rayTestBatch(
            [[0.0, 0.0, 0.5]], [[50.0, 0.0, 0.5]], physicsClientId=scene.client_id
        )
        assert scene.vehicle_id_of_body(hit[0]) == 1
        assert hit[3][0] == pytest.approx(18.0, abs=1e-6)


def test_two_scenes_are_independent():
    a, b = Scene(), Scene()
    try:
        assert a.client_id != b.client_id
        car_ahead = TrafficState.placed(
            [(0.0, 0.0, 0.0), (20.0, 0.0, 0.0)], [(4.0, 1.7, 1.5), (4.0, 1.8, 1.5)]
        )
        a.sync(car_ahead)
        b.sync(TrafficState.placed([(0.0, 0.0, 0.0)], [(4.0, 1.7, 1.5)]))
        ray = ([[0.0, 0.0, 0.5]], [[50.0, 0.0, 0.5]])
        (hit_a,) = pybullet.rayTestBatch(*ray, physicsClientId=a.client_id)
        (hit_b,) = pybullet.rayTestBatch(*ray, physicsClientId=b.client_id)
        assert a.vehicle_id_of_body(hit_a[0]) == 1
        assert hit_b[0] == -1
        a.close()
        # Closing one leaves the other working.
        (hit_b,) = pybullet.rayTestBatch(*ray, physicsClientId=b.client_id)
        assert hit_b[0] == -1
    finally:
        a.close()
        b.close()


def test_close_is_idempotent():
    scene = Scene()
    client = scene.client_id
    scene.close()
    scene.close()
    assert scene.closed and not pybullet.isConnected(physicsClientId=client)
    with pytest.raises(RuntimeError, match="closed"):
        _ = scene.client_id


def test_200_scenes_do_not_grow_memory():
    rng = np.random.default_rng(1)
    state = random_state(rng, 10)

    def cycle() -> None:
        scene = Scene()
        scene.sync(state)
        scene.close()

    for _ in range(20):  # warm-up: allocator pools, lazy imports
        cycle()
    before = rss_mib()
    for _ in range(200):
        cycle()
    assert rss_mib() - before < 15.0


def test_many_episodes_in_one_scene_do_not_grow_memory():
    rng = np.random.default_rng(2)
    with Scene(SceneConfig(max_bodies_per_world=64)) as scene:
        for _ in range(20):
            scene.sync(random_state(rng, 21, first_id=0))
        before = rss_mib()
        for _ in range(150):
            # Same ids each episode, new sizes: every body is replaced.
            scene.sync(random_state(rng, 21, first_id=0))
            assert len(scene.vehicle_ids) == 20
        # One vehicle replaced per step: past the body budget the world resets too.
        pool = random_state(rng, 200)
        for step in range(1, 150):
            rows = np.r_[0, step : step + 20]
            scene.sync(
                TrafficState.placed(
                    np.column_stack([pool.position_m, pool.heading_rad])[rows],
                    np.column_stack([pool.length_m, pool.width_m, pool.height_m])[rows],
                    ids=pool.ids[rows],
                    colors=pool.color_rgb[rows],
                )
            )
            np.testing.assert_array_equal(scene.vehicle_ids, pool.ids[rows[1:]])
            assert scene._created <= 64
        assert pybullet.getNumBodies(physicsClientId=scene.client_id) == 20 + len(
            scene.road_body_uids
        )
        assert rss_mib() - before < 15.0
