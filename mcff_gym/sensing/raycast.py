"""Exact ray casts against yawed boxes and the ground plane (pure numpy).

The scene's collision geometry is simple: a flat ground with its top at
z = 0 and, per vehicle, the boxes of ``mcff_gym.world.vehicle_shape.car_parts``
turned by the vehicle's yaw. Casting against that geometry in closed form
(the slab test) gives the same hits as pybullet's ``rayTestBatch`` on the
same scene (tested ray for ray) without Bullet's per-ray overhead, which
made the LiDAR the env's most expensive stage.

Frames: world (z up); distances in metres along unit ray directions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CASTERS = ("analytic", "pybullet")
"""The LiDAR's casters (``LidarConfig.caster``), the default first: this module's
closed form, and pybullet's ``rayTestBatch`` (the reference)."""

MISS = -2
"""``RayHits.target`` of a ray that hits nothing within range."""
GROUND = -1
"""``RayHits.target`` of a ray that hits the ground plane."""


@dataclass(frozen=True)
class RayHits:
    """First hit of every ray.

    ``distance_m`` (R,) along the ray (inf for a miss); ``target`` (R,) int64
    the index of the object hit, ``GROUND`` or ``MISS``; ``normal`` (R, 3)
    the world normal of the surface hit (zeros for a miss).
    """

    distance_m: np.ndarray
    target: np.ndarray
    normal: np.ndarray


def yaw_rotations(yaw_rad: np.ndarray) -> np.ndarray:
    """(...) yaw about +z (radians) -> (..., 3, 3) rotation matrices."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    zero, one = np.zeros_like(c), np.ones_like(c)
    rows = [(c, -s, zero), (s, c, zero), (zero, zero, one)]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def ray_box_entry(
    origin: np.ndarray,
    directions: np.ndarray,
    centres: np.ndarray,
    half_extents: np.ndarray,
    yaw_rad: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Where rays from one origin enter yawed boxes (slab test).

    ``origin`` (3,) world; ``directions`` (..., 3) unit world directions;
    ``centres`` (..., 3), ``half_extents`` (..., 3) and ``yaw_rad`` (...)
    the boxes, broadcast against the directions. Returns ``(distance (...),
    normal (..., 3))``: the entry distance in metres (inf when the ray misses
    the box or starts inside it) and the world normal of the entered face.
    """
    yaw = np.asarray(yaw_rad, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    rel = origin - np.asarray(centres, dtype=np.float64)
    directions = np.asarray(directions, dtype=np.float64)
    # Into each box's frame (v_local = R^T v), one axis at a time: the arrays
    # are many short vectors, where einsum and matmul are slow.
    o = (c * rel[..., 0] + s * rel[..., 1], c * rel[..., 1] - s * rel[..., 0], rel[..., 2])
    d = (
        c * directions[..., 0] + s * directions[..., 1],
        c * directions[..., 1] - s * directions[..., 0],
        directions[..., 2],
    )
    shape = np.broadcast_shapes(*(a.shape for a in (*o, *d)), half_extents.shape[:-1])
    t_near = np.full(shape, -np.inf)
    t_far = np.full(shape, np.inf)
    axis = np.zeros(shape, dtype=np.int8)
    sign = np.zeros(shape)
    for k in range(3):
        h = half_extents[..., k]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            inv = 1.0 / d[k]
            t1 = (-h - o[k]) * inv
            t2 = (h - o[k]) * inv
        # A ray parallel to a slab is inside it for every t, or for none.
        parallel = d[k] == 0.0
        inside = np.abs(o[k]) <= h
        lo = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
        hi = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
        later = lo > t_near
        t_near = np.where(later, lo, t_near)
        axis = np.where(later, np.int8(k), axis)
        # The entered face faces the ray: its local normal is -sign(d) along the axis.
        sign = np.where(later, -np.sign(d[k]), sign)
        t_far = np.minimum(t_far, hi)
    hit = (t_near <= t_far) & (t_near >= 0.0)
    # Local normal (sign on one axis) back to the world: R n.
    nx = np.where(axis == 0, sign, 0.0)
    ny = np.where(axis == 1, sign, 0.0)
    normal = np.stack([c * nx - s * ny, s * nx + c * ny, np.where(axis == 2, sign, 0.0)], axis=-1)
    return np.where(hit, t_near, np.inf), normal


def _azimuth_window(
    order: np.ndarray, sorted_azimuth: np.ndarray, low: float, high: float
) -> np.ndarray:
    """Indices (into the unsorted rays) of the azimuths in ``[low, high]``, which may wrap +-pi.

    ``order`` sorts the rays by azimuth; ``sorted_azimuth`` is their sorted azimuths.
    """
    pieces = [(max(low, -np.pi), min(high, np.pi))]
    if low < -np.pi:
        pieces.append((low + 2 * np.pi, np.pi))
    if high > np.pi:
        pieces.append((-np.pi, high - 2 * np.pi))
    spans = [
        order[
            np.searchsorted(sorted_azimuth, a, "left") : np.searchsorted(sorted_azimuth, b, "right")
        ]
        for a, b in pieces
    ]
    return np.concatenate(spans)


AZIMUTH_SLACK_RAD = 1e-9
"""Widening of each azimuth window cut from an ``AzimuthIndex``: far above the
rounding between a ray's azimuth and its rotated one (~1e-15 rad), so that the
window still holds every ray the exact test then keeps."""


@dataclass(frozen=True)
class AzimuthIndex:
    """Rays sorted by azimuth in a frame turned by ``yaw_rad`` about +z from the world.

    ``order`` (R,) sorts the rays by their azimuth in that frame;
    ``sorted_azimuth`` (R,) those azimuths, in [-pi, pi]. A LiDAR's rays are
    fixed in its own frame, so it sorts them once (``azimuth_index``) instead
    of every sweep; each sweep only names the frame's yaw.
    """

    order: np.ndarray
    sorted_azimuth: np.ndarray
    yaw_rad: float = 0.0


def azimuth_index(directions: np.ndarray, yaw_rad: float = 0.0) -> AzimuthIndex:
    """(R, 3) directions in some frame -> their ``AzimuthIndex`` (that frame's yaw ``yaw_rad``)."""
    azimuth = np.arctan2(directions[:, 1], directions[:, 0])
    order = np.argsort(azimuth, kind="stable")
    return AzimuthIndex(order=order, sorted_azimuth=azimuth[order], yaw_rad=float(yaw_rad))


def ray_sphere_candidates(
    origin: np.ndarray,
    directions: np.ndarray,
    centres: np.ndarray,
    radii: np.ndarray,
    max_range_m: float,
    index: AzimuthIndex | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (ray, sphere) whose ray segment ``[0, max_range_m]`` meets the sphere.

    ``directions`` (R, 3) unit; ``centres`` (N, 3); ``radii`` (N,). Returns
    ``(ray_index, sphere_index)`` int arrays of the same length, sorted by
    sphere: exactly the rays that pass within a sphere's radius of its centre
    before ``max_range_m``, hence every ray that can hit an object inside it.

    Rays are first narrowed by azimuth (a sorted search per sphere, so the
    cost grows with the candidates rather than with R x N), then tested exactly.
    ``index``: the rays already sorted by azimuth in a yawed frame (by default
    they are sorted here, in the world frame); its windows are widened by
    ``AZIMUTH_SLACK_RAD``, which only adds rays that the exact test drops.
    """
    offset = np.asarray(centres, dtype=np.float64) - origin  # (N, 3)
    radii = np.asarray(radii, dtype=np.float64)
    distance = np.linalg.norm(offset, axis=1)
    if index is None:
        index = azimuth_index(directions)
        slack, yaw = 0.0, 0.0
    else:
        slack, yaw = AZIMUTH_SLACK_RAD, index.yaw_rad
    order, sorted_azimuth = index.order, index.sorted_azimuth
    # Azimuthal half-width of the cone from the origin that holds the sphere:
    # sin(w) = sin(delta) / cos(elevation); the whole circle when the cone holds a pole.
    with np.errstate(divide="ignore", invalid="ignore"):
        sin_delta = np.where(distance > radii, radii / distance, 1.0)
        cos_elevation = np.sqrt(offset[:, 0] ** 2 + offset[:, 1] ** 2) / distance
        ratio = np.where(cos_elevation > sin_delta, sin_delta / cos_elevation, 2.0)
    centre_azimuth = np.arctan2(offset[:, 1], offset[:, 0])
    if yaw != 0.0:
        # Into the index's frame, wrapped to [-pi, pi) (a window of half-width
        # below pi / 2 then wraps at most once, as _azimuth_window expects).
        centre_azimuth = np.mod(centre_azimuth - yaw + np.pi, 2.0 * np.pi) - np.pi
    parts_rays, parts_spheres = [], []
    for k in np.flatnonzero(distance - radii <= max_range_m):
        if ratio[k] >= 1.0:
            picked = order
        else:
            width = float(np.arcsin(ratio[k])) + slack
            picked = _azimuth_window(
                order, sorted_azimuth, centre_azimuth[k] - width, centre_azimuth[k] + width
            )
        # Exact: the segment's point nearest the centre lies within the radius,
        # |offset - a d|^2 = |offset|^2 - a (2 p - a) with a = clip(p, 0, range).
        projection = directions[picked] @ offset[k]
        nearest = np.clip(projection, 0.0, max_range_m)
        meets = distance[k] ** 2 - nearest * (2.0 * projection - nearest) <= radii[k] ** 2
        parts_rays.append(picked[meets])
        parts_spheres.append(np.full(int(meets.sum()), k, dtype=np.int64))
    if not parts_rays:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    return np.concatenate(parts_rays).astype(np.int64), np.concatenate(parts_spheres)


def cast_rays(
    origin: np.ndarray,
    directions: np.ndarray,
    max_range_m: float,
    parts_centre: np.ndarray,
    parts_half: np.ndarray,
    yaw_rad: np.ndarray,
    ground_z_m: float = 0.0,
    index: AzimuthIndex | None = None,
) -> RayHits:
    """First hits of rays among N objects made of P yawed boxes each, and the ground.

    ``origin`` (3,) world, above the ground; ``directions`` (R, 3) unit world;
    ``parts_centre`` (N, P, 3) world box centres; ``parts_half`` (N, P, 3)
    half extents; ``yaw_rad`` (N,) each object's yaw (all its boxes share
    it); the ground is the plane ``z = ground_z_m``. A hit farther than
    ``max_range_m`` is a miss. ``index``: the rays sorted by azimuth once
    (``ray_sphere_candidates``); the hits are the same with or without it.
    """
    origin = np.asarray(origin, dtype=np.float64)
    directions = np.asarray(directions, dtype=np.float64)
    rays = len(directions)
    down = directions[:, 2] < 0.0
    ground = (ground_z_m - origin[2]) / np.where(down, directions[:, 2], -1.0)
    distance = np.where(down & (ground >= 0.0), ground, np.inf)
    target = np.full(rays, GROUND, dtype=np.int64)
    normal = np.zeros((rays, 3))
    normal[:, 2] = 1.0

    n_objects = len(parts_centre)
    if n_objects:
        # One bounding sphere per object culls the (ray, object) pairs to test.
        # Any centre will do: the radius reaches every corner of every part
        # whatever its yaw (a corner is at most |half| from its part's centre).
        centre = parts_centre.mean(axis=1)
        reach = np.linalg.norm(parts_centre - centre[:, None, :], axis=-1)
        radius = (reach + np.linalg.norm(parts_half, axis=-1)).max(axis=1)
        ray_index, obj = ray_sphere_candidates(
            origin, directions, centre, radius, max_range_m, index
        )
        if len(ray_index):
            t, n = ray_box_entry(
                origin,
                directions[ray_index, None, :],
                parts_centre[obj],
                parts_half[obj],
                yaw_rad[obj, None],
            )  # (M, P), (M, P, 3)
            part = np.argmin(t, axis=1)
            t_pair = t[np.arange(len(t)), part]
            n_pair = n[np.arange(len(t)), part]
            # Nearest pair per ray: sort by (ray, distance) and keep each ray's first.
            order = np.lexsort((t_pair, ray_index))
            first = np.ones(len(order), dtype=bool)
            first[1:] = ray_index[order][1:] != ray_index[order][:-1]
            best = order[first]
            closer = t_pair[best] < distance[ray_index[best]]
            best = best[closer]
            hit_rays = ray_index[best]
            distance[hit_rays] = t_pair[best]
            target[hit_rays] = obj[best]
            normal[hit_rays] = n_pair[best]

    missed = ~(distance <= max_range_m)
    distance[missed] = np.inf
    target[missed] = MISS
    normal[missed] = 0.0
    return RayHits(distance_m=distance, target=target, normal=normal)
