"""The road in the camera image, in closed form (pure numpy).

TinyRenderer spends most of a frame on the road: the ground and asphalt
quads cover half the image and every covered sample runs its fragment shader,
so a ground box alone cost ~14-16 ms a frame where ten 1 m boxes cost
~0.02 ms more than an empty scene (an ad-hoc timing under load). The road is
simple, though: axis-aligned boxes (``mcff_gym.world.scene.road_boxes``) flat-shaded
by one fixed light, so each visible face has one colour. This module casts
one ray per pixel sample against the road's planes instead, and the camera
composites the vehicles, still drawn by TinyRenderer, over it.

It reproduces TinyRenderer's conventions so that the pixels agree:

- samples: pixel ``(u, v)`` is sampled on the ray ``K^-1 (u, v, 1)`` (the
  camera's centre-of-pixel intrinsics; ``mcff_gym.sensing.camera.projection_matrix``);
- faces: a ray going down meets a marking's top (z = marking height), else a
  marking's side face between that height and the asphalt, else the asphalt
  top (z = 0), else (seen from beside the road) the asphalt's side, else the
  ground top (z = -ground drop); back faces are culled, so only the faces
  turned towards the camera are ever seen;
- far plane: fragments deeper than ``far_m`` along the optical axis are
  discarded (sky), as TinyRenderer discards clip depths beyond it;
- shading: :func:`shade`, TinyRenderer's flat shading of a white-textured
  box with ambient, diffuse and specular coefficients (exponent 2).

``tests/mcff_gym/test_road_image.py`` checks it against TinyRenderer on
rendered frames, pixel for pixel but for the odd sample on a marking's edge,
where float32 (TinyRenderer) and float64 (here) round apart: 12 of 2.6 million
pixels over 49 env frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike

ROAD_RENDERERS = ("analytic", "tinyrenderer")
"""``SceneConfig.road_renderer`` values: this module, or TinyRenderer drawing the road's boxes."""

SPECULAR_EXPONENT = 2.0
"""TinyRenderer's specular exponent for an untextured shape."""

FACE_NORMALS = np.array(
    [
        [0.0, 0.0, 1.0],  # top
        [-1.0, 0.0, 0.0],  # side facing -x
        [1.0, 0.0, 0.0],  # side facing +x
        [0.0, -1.0, 0.0],  # side facing -y
        [0.0, 1.0, 0.0],  # side facing +y
    ]
)
"""Outward normals of the faces a ray from above can meet, indexed by face."""
TOP, MINUS_X, PLUS_X, MINUS_Y, PLUS_Y = range(5)


def shade(
    rgb: ArrayLike,
    normal: ArrayLike,
    light_direction: ArrayLike,
    ambient: float,
    diffuse: float,
    specular: float,
) -> np.ndarray:
    """TinyRenderer's colour of a flat face: (..., 3) rgb in [0, 1], (..., 3) unit normals -> uint8.

    In float32 as TinyRenderer computes it: the texel (white, 255) times the
    colour truncated to an integer ``c``, then
    ``int(ambient c + (diffuse max(0, n.l) + specular max(0, r_z)^2) c)``
    capped at 255, with ``l`` the unit light direction and ``r`` the light
    reflected about ``n``.
    """
    f32 = np.float32
    light = np.asarray(light_direction, dtype=f32)
    light = light / np.linalg.norm(light)
    n = np.asarray(normal, dtype=f32)
    n_dot_l = (n * light).sum(axis=-1, keepdims=True, dtype=f32)
    reflected = n * (f32(2.0) * n_dot_l) - light
    reflected = reflected / np.linalg.norm(reflected, axis=-1, keepdims=True).astype(f32)
    spec = np.maximum(reflected[..., 2:3], f32(0.0)) ** f32(SPECULAR_EXPONENT)
    lit = f32(diffuse) * np.maximum(f32(0.0), n_dot_l) + f32(specular) * spec
    base = np.floor(f32(255.0) * np.asarray(rgb, dtype=f32))
    value = f32(ambient) * base + lit * base
    return np.minimum(np.floor(value), 255).astype(np.uint8)


@dataclass(frozen=True)
class RoadLayout:
    """The road's geometry in the world frame, metres (``mcff_gym.world.scene.road_boxes``).

    Along x the treadmill spans ``[snap + x_min, snap + x_max]``, with
    ``snap`` the ego's x floored to a multiple of ``dash_period``. Asphalt
    covers ``|y - asphalt_center_y| <= asphalt_half_width``, the ground
    ``|y - asphalt_center_y| <= ground_half_width``. Solid lines are centred at
    ``solid_y``, dashed ones at ``dashed_y`` (painted where
    ``x mod dash_period <= dash_length``), each ``marking_half_width`` wide on
    either side and ``marking_height`` tall; the ground's top lies at
    ``-ground_drop``.
    """

    x_min: float
    x_max: float
    asphalt_center_y: float
    asphalt_half_width: float
    ground_half_width: float
    solid_y: tuple[float, ...]
    dashed_y: tuple[float, ...]
    dash_length: float
    dash_period: float
    marking_half_width: float
    marking_height: float
    ground_drop: float


@dataclass(frozen=True)
class RoadColors:
    """uint8 colours: ``asphalt`` and ``marking`` (5, 3) per face of
    :data:`FACE_NORMALS`; ``ground`` (3,) its top; ``sky`` (3,)."""

    asphalt: np.ndarray
    ground: np.ndarray
    marking: np.ndarray
    sky: np.ndarray

    def table(self) -> np.ndarray:
        """(12, 3) uint8 colour of each surface code of :func:`road_surface`."""
        return np.vstack([self.sky, self.ground, self.asphalt, self.marking]).astype(np.uint8)

    @cached_property
    def words(self) -> np.ndarray:
        """(12,) uint32: :meth:`table` as opaque RGBA pixels, for whole-pixel composites."""
        table = self.table()
        rgba = np.column_stack([table, np.full(len(table), 255, np.uint8)])
        return np.ascontiguousarray(rgba).view(np.uint32)[:, 0]


def pixel_rays(intrinsics: np.ndarray, height: int, width: int) -> np.ndarray:
    """(3, 3) K -> (H, W, 3) camera-frame rays ``K^-1 (u, v, 1)`` (z = 1: depth = ray parameter)."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    k = np.asarray(intrinsics, dtype=np.float64)
    return np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], axis=-1)


def _inside_markings(layout: RoadLayout, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(M,) points -> (M,) index of their marking (into solid_y + dashed_y), -1 for none."""
    index = np.full(x.shape, -1, dtype=np.int64)
    half = layout.marking_half_width
    for i, line_y in enumerate(layout.solid_y):
        index[np.abs(y - line_y) <= half] = i
    if layout.dashed_y:
        painted = np.mod(x, layout.dash_period) <= layout.dash_length
        for j, line_y in enumerate(layout.dashed_y):
            index[painted & (np.abs(y - line_y) <= half)] = len(layout.solid_y) + j
    return index


SKY, GROUND, ASPHALT, MARKING = 0, 1, 2, 7
"""Surface codes of :func:`road_surface`: face ``f`` of the asphalt is ``ASPHALT + f``, of a
marking ``MARKING + f`` (:data:`FACE_NORMALS` order)."""


def road_image(
    layout: RoadLayout,
    colors: RoadColors,
    rays_cam: np.ndarray,
    world_from_camera: np.ndarray,
    snap_x: float,
    far_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The road as the camera sees it, with no vehicles: :func:`road_surface` in colour.

    Returns ``rgb`` (H, W, 3) uint8 (``colors.sky`` where no road face is
    hit), ``depth`` (H, W) float32 metres and ``surface`` (H, W) uint8 codes.
    """
    surface, depth = road_surface(layout, rays_cam, world_from_camera, snap_x, far_m)
    return colors.table()[surface], depth, surface


def road_surface(
    layout: RoadLayout,
    rays_cam: np.ndarray,
    world_from_camera: np.ndarray,
    snap_x: float,
    far_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Which road face each pixel sees, and how deep.

    ``rays_cam`` (H, W, 3) from :func:`pixel_rays`; ``world_from_camera``
    (4, 4); ``snap_x`` the treadmill's x (metres). Returns ``surface`` (H, W)
    uint8 codes (:data:`SKY`, :data:`GROUND`, ``ASPHALT + face``,
    ``MARKING + face``) and ``depth`` (H, W) float32 metres along the optical
    axis (``far_m`` for the sky).
    """
    height, width = rays_cam.shape[:2]
    pose = np.asarray(world_from_camera, dtype=np.float64)
    rays = rays_cam.reshape(-1, 3) @ pose[:3, :3].T
    # Only rays going down can meet the road.
    down = np.flatnonzero(rays[:, 2] < 0.0)
    return road_surface_of(layout, rays[down], down, (height, width), pose, snap_x, far_m)


def downward_rays(rays_cam: np.ndarray, world_from_camera: np.ndarray) -> np.ndarray:
    """Flat indices of the (H, W, 3) camera rays that go down (world z < 0) from this pose.

    A ray's world z is the rotation's last row times the ray, so the set is
    the same for every pose that shares that row: every pose of a level
    camera on a yawing ego (``Camera`` keeps it between frames).
    """
    pose = np.asarray(world_from_camera, dtype=np.float64)
    return np.flatnonzero(rays_cam.reshape(-1, 3) @ pose[2, :3] < 0.0)


def road_surface_of(
    layout: RoadLayout,
    d: np.ndarray,
    down: np.ndarray,
    image_hw: tuple[int, int],
    world_from_camera: np.ndarray,
    snap_x: float,
    far_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`road_surface` from the downward rays alone.

    ``d`` (M, 3) world directions of the rays with flat pixel indices ``down``
    (M,), the only ones that can meet the road; every other pixel is sky.
    """
    height, width = image_hw
    origin = np.asarray(world_from_camera, dtype=np.float64)[:3, 3]
    surface = np.zeros(height * width, dtype=np.uint8)
    depth = np.full(height * width, far_m, dtype=np.float32)
    x_lo, x_hi = snap_x + layout.x_min, snap_x + layout.x_max

    def on_plane(z: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = (z - origin[2]) / d[:, 2]
        return t, origin[0] + t * d[:, 0], origin[1] + t * d[:, 1]

    t_top, x_top, y_top = on_plane(layout.marking_height)
    t_road, x_road, y_road = on_plane(0.0)
    t_ground, x_ground, y_ground = on_plane(-layout.ground_drop)
    on_top = _inside_markings(layout, x_top, y_top)
    on_foot = _inside_markings(layout, x_road, y_road)
    road_visible = (x_road >= x_lo) & (x_road <= x_hi) & (t_road <= far_m)
    top = (on_top >= 0) & (x_top >= x_lo) & (x_top <= x_hi) & (t_top <= far_m)
    # Entered through a side: on a marking's footprint at z = 0 but not at its top.
    side = ~top & (on_foot >= 0) & road_visible
    asphalt = (
        ~top
        & ~side
        & road_visible
        & (np.abs(y_road - layout.asphalt_center_y) <= layout.asphalt_half_width)
    )
    ground_visible = (x_ground >= x_lo) & (x_ground <= x_hi) & (t_ground <= far_m)
    rest = ~(top | side | asphalt) & ground_visible
    offset = y_ground - layout.asphalt_center_y
    # Seen from beside the road (the ego off it), the asphalt's edge shows above the ground.
    asphalt_side = rest & (np.abs(offset) <= layout.asphalt_half_width)
    ground = rest & ~asphalt_side & (np.abs(offset) <= layout.ground_half_width)
    # The masks are disjoint: each face writes its own pixels.
    code = np.zeros(len(down), dtype=np.uint8)
    t_hit = np.full(len(down), far_m)
    for mask, value, t in (
        (top, MARKING + TOP, t_top),
        (asphalt, ASPHALT + TOP, t_road),
        (ground, GROUND, t_ground),
    ):
        code[mask] = value
        t_hit[mask] = t[mask]
    if np.any(side):
        face, t_side = _side_faces(layout, d[side], origin, on_foot[side], x_road[side])
        code[side] = MARKING + face
        t_hit[side] = t_side
    if np.any(asphalt_side):
        dy = d[asphalt_side, 1]
        y_face = layout.asphalt_center_y + np.where(dy < 0, 1.0, -1.0) * layout.asphalt_half_width
        code[asphalt_side] = ASPHALT + np.where(dy < 0, PLUS_Y, MINUS_Y)
        t_hit[asphalt_side] = (y_face - origin[1]) / dy
    surface[down] = code
    depth[down] = t_hit
    return surface.reshape(height, width), depth.reshape(height, width)


def _side_faces(
    layout: RoadLayout,
    rays: np.ndarray,
    origin: np.ndarray,
    marking: np.ndarray,
    x_road: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Rays (M, 3) entering marking ``marking`` (M,) through a side -> (face, depth).

    ``x_road`` (M,) is where each ray meets z = 0 (inside the marking's footprint).

    The entry face is the slab (x or y) whose entry comes last, as in a
    ray-box slab test; along x a dash spans ``[k period, k period + length]``
    for the period ``k`` its footprint hit lies in (solid lines span the
    treadmill, so they are only ever entered along y).
    """
    lines_y = np.array(layout.solid_y + layout.dashed_y, dtype=np.float64)
    centre_y = lines_y[marking]
    dashed = marking >= len(layout.solid_y)
    with np.errstate(divide="ignore", invalid="ignore"):
        half = np.where(rays[:, 1] > 0, -1.0, 1.0) * layout.marking_half_width
        y_face = centre_y + half
        t_y = (y_face - origin[1]) / rays[:, 1]
        start = np.floor(x_road / layout.dash_period) * layout.dash_period
        x_face = np.where(rays[:, 0] > 0, start, start + layout.dash_length)
        t_x = np.where(dashed, (x_face - origin[0]) / rays[:, 0], -np.inf)
    t_y = np.where(np.isfinite(t_y), t_y, -np.inf)
    t_x = np.where(np.isfinite(t_x), t_x, -np.inf)
    along_x = t_x > t_y
    face = np.where(
        along_x,
        np.where(rays[:, 0] > 0, MINUS_X, PLUS_X),
        np.where(rays[:, 1] > 0, MINUS_Y, PLUS_Y),
    )
    return face, np.maximum(t_x, t_y)


def snap(ego_x: float, dash_period: float) -> float:
    """The treadmill's x for an ego at ``ego_x``: floored to a multiple of the dash period."""
    return math.floor(float(ego_x) / dash_period) * dash_period
