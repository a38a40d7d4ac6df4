"""Closed-form ray casts: slab test, sphere cull, nearest hit among boxes and the ground."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mcff_gym.sensing.raycast import (
    GROUND,
    MISS,
    cast_rays,
    ray_box_entry,
    ray_sphere_candidates,
    yaw_rotations,
)

ORIGIN = np.zeros(3)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_axis_aligned_box_closed_form():
    centre, half = np.array([10.0, 0.0, 0.0]), np.array([2.0, 1.0, 0.5])
    t, n = ray_box_entry(ORIGIN, np.array([1.0, 0.0, 0.0]), centre, half, np.array(0.0))
    assert t == pytest.approx(8.0)
    np.testing.assert_allclose(n, [-1.0, 0.0, 0.0])
    # Through the top face at 45 degrees down onto it from above.
    origin = np.array([10.0, -3.0, 3.0])
    t, n = ray_box_entry(origin, _unit([0.0, 1.0, -1.0]), centre, half, np.array(0.0))
    assert t == pytest.approx(2.5 * np.sqrt(2.0))
    np.testing.assert_allclose(n, [0.0, 0.0, 1.0], atol=1e-12)


def test_yaw_turns_the_box():
    # A 4 x 2 box turned by 90 degrees presents its long side along y.
    centre, half = np.array([10.0, 0.0, 0.0]), np.array([2.0, 1.0, 0.5])
    t, n = ray_box_entry(ORIGIN, np.array([1.0, 0.0, 0.0]), centre, half, np.array(np.pi / 2))
    assert t == pytest.approx(9.0)
    np.testing.assert_allclose(n, [-1.0, 0.0, 0.0], atol=1e-12)
    # At 45 degrees the narrow slab (half width 1) limits the chord through
    # the centre: it enters 1 / sin(45) = sqrt(2) before the centre.
    t, _ = ray_box_entry(ORIGIN, np.array([1.0, 0.0, 0.0]), centre, half, np.array(np.pi / 4))
    assert t == pytest.approx(10.0 - np.sqrt(2.0))


@pytest.mark.parametrize(
    ("origin", "direction"),
    [
        ((10.0, 0.0, 0.0), (1.0, 0.0, 0.0)),  # starts inside
        ((0.0, 0.0, 0.0), (-1.0, 0.0, 0.0)),  # points away
        ((0.0, 5.0, 0.0), (1.0, 0.0, 0.0)),  # parallel to the y slab, outside it
        ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0)),  # parallel, on the face plane: grazes it
    ],
)
def test_misses(origin, direction):
    centre, half = np.array([10.0, 0.0, 0.0]), np.array([2.0, 1.0, 0.5])
    t, _ = ray_box_entry(np.array(origin), np.array(direction), centre, half, np.array(0.0))
    if origin[1] == 1.0:
        assert t == pytest.approx(8.0)  # a closed box: its surface counts
    else:
        assert t == np.inf


def test_yaw_rotations_are_rotations():
    yaw = np.linspace(-4, 4, 9)
    r = yaw_rotations(yaw)
    np.testing.assert_allclose(
        r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12
    )
    np.testing.assert_allclose(r[:, :2, 0], np.column_stack([np.cos(yaw), np.sin(yaw)]))


@settings(max_examples=200, deadline=None)
@given(
    direction=st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 0.1),
    centre=st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(-3, 3)),
    half=st.tuples(*[st.floats(0.1, 3)] * 3),
    yaw=st.floats(-np.pi, np.pi),
)
def test_entry_point_is_on_the_surface_and_the_ray_is_outside_before_it(
    direction, centre, half, yaw
):
    d = _unit(direction)
    c, h = np.array(centre), np.array(half)
    t, n = ray_box_entry(ORIGIN, d, c, h, np.array(yaw))
    rotation = yaw_rotations(np.array(yaw))

    def local(points: np.ndarray) -> np.ndarray:
        return (points - c) @ rotation  # R^T (p - c) for row vectors

    samples = np.linspace(0.0, 60.0, 6001)[:, None] * d
    # Strictly inside (by 1 um): a ray that grazes a face plane is inside or
    # outside it by rounding alone.
    inside = np.all(np.abs(local(samples)) < h - 1e-6, axis=1)
    starts_inside = np.all(np.abs(local(ORIGIN[None]))[0] <= h)
    if not np.isfinite(t):
        # Starting outside, a miss never enters (up to the sampling step).
        assert starts_inside or not inside.any()
        return
    p = local((t * d)[None])[0]
    assert np.all(np.abs(p) <= h + 1e-9)
    assert np.isclose(np.abs(p), h, atol=1e-9).any()
    # The normal is a unit face normal that faces the ray.
    assert np.linalg.norm(n) == pytest.approx(1.0)
    assert np.dot(n, d) <= 1e-12
    # No sample before the entry lies inside.
    assert not inside[np.linalg.norm(samples, axis=1) < t - 1e-6].any()


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    count=st.integers(1, 12),
    max_range=st.floats(5.0, 80.0),
)
def test_sphere_cull_equals_the_brute_force_test(seed, count, max_range):
    rng = np.random.default_rng(seed)
    directions = _unit(rng.normal(size=(2000, 3)))
    origin = rng.normal(size=3)
    # Spheres everywhere, some round the origin (the whole circle), some near the poles.
    centres = origin + rng.normal(size=(count, 3)) * rng.choice([1.0, 10.0, 40.0], size=(count, 1))
    radii = rng.uniform(0.3, 4.0, size=count)
    rays, spheres = ray_sphere_candidates(origin, directions, centres, radii, max_range)
    offset = centres - origin
    # Distance from each centre to each ray's nearest point on [0, max_range].
    nearest = np.clip(directions @ offset.T, 0.0, max_range)[..., None] * directions[:, None]
    meets = np.linalg.norm(nearest - offset[None], axis=-1) <= radii
    expected = set(zip(*np.nonzero(meets), strict=True))
    assert set(zip(rays.tolist(), spheres.tolist(), strict=True)) == expected
    assert len(rays) == len(expected)


def test_cast_takes_the_nearest_of_boxes_and_ground():
    origin = np.array([0.0, 0.0, 1.5])
    directions = _unit([[1.0, 0.0, 0.0], [1.0, 0.0, -0.1], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
    # Two objects of two boxes each; the second stands behind the first along +x.
    centres = np.array([[[10.0, 0.0, 1.0], [10.0, 0.0, 2.5]], [[20.0, 0.0, 1.0], [20.0, 0.0, 2.5]]])
    half = np.full((2, 2, 3), 0.5)
    hits = cast_rays(origin, directions, 30.0, centres, half, np.zeros(2))
    assert hits.target.tolist() == [0, 0, MISS, GROUND]
    assert hits.distance_m[0] == pytest.approx(9.5)
    # Ray 1 drops 0.1 per metre: it enters the first box's face at x = 9.5.
    assert hits.distance_m[1] == pytest.approx(9.5 * np.sqrt(1.01))
    assert hits.distance_m[2] == np.inf
    assert hits.distance_m[3] == pytest.approx(1.5)
    np.testing.assert_allclose(hits.normal[3], [0, 0, 1])
    np.testing.assert_allclose(hits.normal[2], [0, 0, 0])
    # Out of range: the box at 9.5 m and the ground farther down the ray are misses.
    short = cast_rays(origin, directions[:2], 9.0, centres, half, np.zeros(2))
    assert short.target.tolist() == [MISS, MISS]
    # Without the first object, ray 0 reaches the second one.
    far = cast_rays(origin, directions[:1], 30.0, centres[1:], half[1:], np.zeros(1))
    assert far.target.tolist() == [0] and far.distance_m[0] == pytest.approx(19.5)
