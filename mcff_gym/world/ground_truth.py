"""KITTI ground-truth labels from the simulator's state and the sensors' id buffers.

Pure numpy (no pybullet): the labels come from the traffic state (poses and
sizes), the camera's per-pixel ``vehicle_id`` mask and the LiDAR's per-hit
``vehicle_id``, all taken *before* any sensor degradation.

Conventions (docs/design.md §1):

- World frame: right-handed, z up, the road at z = 0 (``TrafficState``).
  Vehicle frame: x forward, y left, z up, origin at the centre of the
  footprint on the ground (``vehicle_shape.car_parts``).
- The 3D box ``h w l x y z ry`` is the tight box of the whole car shape (the
  union of its part boxes) in the rectified camera frame, ``(x, y, z)`` the
  centre of its bottom face. ``ry`` is read from the heading projected onto
  the camera's x-z plane, so the box is exact for a level camera (the rig's
  default) and the nearest upright box otherwise.
- Pixels: pixel ``(row r, column c)`` has its centre at ``(u, v) = (c, r)``
  in the coordinates of ``P2`` (KITTI's and ``detector.boxes.geometry``'s
  convention), so the image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]`` and
  a 2D box ``left, top, right, bottom`` holds the extreme pixel centres.

Per object:

- ``bbox``: the bounding box of the vehicle's pixels in the id mask (what the
  camera really shows, occluders and image border included).
- ``truncated``: the fraction of the area of the full projected extent (the
  bounding box of the car shape's projection, clipped at the near plane)
  lying outside the image.
- visible fraction: visible mask pixels over the pixels that the car's full,
  unoccluded silhouette covers inside the image. The silhouette is computed
  exactly, without another render: every face of every part box is clipped
  at the near plane, projected with ``P2`` (a convex polygon) and rasterised
  at the pixel centres; the union of a convex body's faces is its silhouette.
- ``occluded``: 0 if the visible fraction is > 0.8, 1 if > 0.4, 2 if > 0.1,
  else 3.
- difficulty: KITTI's easy / moderate / hard with the pixel heights 40 and
  25 scaled by ``H / 375`` (0, 1, 2; -1 when none applies).

Without a render (``geometric_view``, the oracle's pixel-free path) the id
mask is painted from the same exact silhouettes, far to near.

A vehicle yields a label when at least ``min_visible_px`` pixels of the id
mask show it (default ``MIN_VISIBLE_PX = 4``: fewer pixels cannot give a 2D
box with any extent, and such objects fall below every difficulty's height
threshold anyway). Vehicles behind the camera or hidden therefore yield no
label, and a scene without other vehicles gives empty arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from detector.boxes.geometry import alpha_from_box, boxes_to_corners, wrap_angle
from detector.frames import KITTI_IMAGE_HEIGHT_PX, Calibration, ObjectLabels
from mcff_gym.world.vehicle_shape import car_parts

if TYPE_CHECKING:
    from mcff_gym.world.traffic import TrafficState

MIN_VISIBLE_PX = 4
"""Fewest id-mask pixels for which a vehicle gets a label."""

NEAR_M = 0.05
"""Homogeneous depth (metres) at which geometry is clipped before projection."""

EASY_HEIGHT_PX = 40.0
MODERATE_HEIGHT_PX = 25.0
"""KITTI's minimum 2D box heights at 375 px image height (hard uses 25 as well)."""

# Corners of a box from its centre and half extents: sign patterns (8, 3).
_BOX_SIGNS = np.array(
    [
        [-1, -1, -1],
        [1, -1, -1],
        [1, 1, -1],
        [-1, 1, -1],
        [-1, -1, 1],
        [1, -1, 1],
        [1, 1, 1],
        [-1, 1, 1],
    ],
    dtype=np.float64,
)
# The six faces of such a box, each a cycle of four corner indices.
_BOX_FACES = np.array(
    [
        [0, 1, 2, 3],
        [4, 5, 6, 7],
        [0, 1, 5, 4],
        [1, 2, 6, 5],
        [2, 3, 7, 6],
        [3, 0, 4, 7],
    ]
)


@dataclass(frozen=True)
class GroundTruth:
    """Ground truth of one frame, N labelled vehicles in the same row order.

    ``labels`` KITTI label fields (type ``Car``); ``corners`` (N, 8, 3) box
    corners in the rectified camera frame (metres, KITTI devkit order);
    ``vehicle_ids`` (N,) ``TrafficState.ids``; ``lidar_hits`` (N,) LiDAR
    returns on the vehicle (-1: no LiDAR was cast); ``difficulty`` (N,) 0 easy, 1 moderate, 2 hard,
    -1 none; ``visible_fraction`` (N,) in [0, 1].
    """

    labels: ObjectLabels
    corners: np.ndarray
    vehicle_ids: np.ndarray
    lidar_hits: np.ndarray
    difficulty: np.ndarray
    visible_fraction: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.labels)
        assert self.corners.shape == (n, 8, 3)
        for name in ("vehicle_ids", "lidar_hits", "difficulty", "visible_fraction"):
            assert getattr(self, name).shape == (n,), name

    def __len__(self) -> int:
        return len(self.labels)

    @classmethod
    def empty(cls) -> GroundTruth:
        return cls(
            labels=ObjectLabels.empty(),
            corners=np.zeros((0, 8, 3)),
            vehicle_ids=np.zeros(0, dtype=np.int64),
            lidar_hits=np.zeros(0, dtype=np.int64),
            difficulty=np.zeros(0, dtype=np.int64),
            visible_fraction=np.zeros(0),
        )


# --- pure pieces -----------------------------------------------------------------


def occlusion_level(visible_fraction: np.ndarray) -> np.ndarray:
    """(N,) visible fractions -> (N,) int64 KITTI occlusion levels 0-3 (docs/design.md §1)."""
    f = np.asarray(visible_fraction, dtype=np.float64)
    return np.select([f > 0.8, f > 0.4, f > 0.1], [0, 1, 2], default=3).astype(np.int64)


def difficulty_level(
    height_px: np.ndarray,
    occluded: np.ndarray,
    truncated: np.ndarray,
    image_height_px: int,
) -> np.ndarray:
    """KITTI difficulty per object: 0 easy, 1 moderate, 2 hard, -1 none.

    ``height_px`` (N,) 2D box heights (bottom - top), ``occluded`` (N,)
    levels 0-3, ``truncated`` (N,) fractions; the pixel thresholds (40 easy,
    25 moderate and hard) are scaled by ``image_height_px / 375``.
    """
    if image_height_px <= 0:
        raise ValueError(f"image_height_px must be > 0, got {image_height_px}")
    scale = image_height_px / KITTI_IMAGE_HEIGHT_PX
    height = np.asarray(height_px, dtype=np.float64)
    occ = np.asarray(occluded)
    trunc = np.asarray(truncated, dtype=np.float64)
    easy = (height >= EASY_HEIGHT_PX * scale) & (occ <= 0) & (trunc <= 0.15)
    moderate = (height >= MODERATE_HEIGHT_PX * scale) & (occ <= 1) & (trunc <= 0.30)
    hard = (height >= MODERATE_HEIGHT_PX * scale) & (occ <= 2) & (trunc <= 0.50)
    return np.select([easy, moderate, hard], [0, 1, 2], default=-1).astype(np.int64)


def part_corners(parts: np.ndarray) -> np.ndarray:
    """(..., 2, 3) part centres and half extents -> (..., 8, 3) corners, same frame."""
    parts = np.asarray(parts, dtype=np.float64)
    return parts[..., None, 0, :] + parts[..., None, 1, :] * _BOX_SIGNS


def tight_box(parts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, 2, 3) parts -> ``(bottom_centre (3,), size (3,) l w h)`` of their union's tight box.

    Vehicle frame (x forward, y left, z up), metres.
    """
    parts = np.asarray(parts, dtype=np.float64)
    lo = (parts[:, 0] - parts[:, 1]).min(axis=0)
    hi = (parts[:, 0] + parts[:, 1]).max(axis=0)
    centre = 0.5 * (lo + hi)
    return np.array([centre[0], centre[1], lo[2]]), hi - lo


def world_from_vehicle(position_m: np.ndarray, heading_rad: np.ndarray) -> np.ndarray:
    """(N, 2) ground positions and (N,) yaw (world frame, z up) -> (N, 4, 4) transforms."""
    position = np.asarray(position_m, dtype=np.float64).reshape(-1, 2)
    yaw = np.asarray(heading_rad, dtype=np.float64).reshape(-1)
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.zeros((len(yaw), 4, 4))
    out[:, 0, 0], out[:, 0, 1] = c, -s
    out[:, 1, 0], out[:, 1, 1] = s, c
    out[:, 2, 2] = 1.0
    out[:, 0, 3], out[:, 1, 3] = position[:, 0], position[:, 1]
    out[:, 3, 3] = 1.0
    return out


def clip_polygons_near(hom: np.ndarray, near: float = NEAR_M) -> tuple[np.ndarray, np.ndarray]:
    """Clip (F, K, 3) homogeneous image points of convex polygons at depth ``near``.

    Sutherland-Hodgman against one plane, vectorised: each edge ``k -> k+1``
    emits its tail if in front and the crossing point if it crosses, so the
    result keeps the cyclic order in (F, 2K, 3) slots with a (F, 2K) validity
    mask. The projection ``P2 [X; 1]`` is linear in the 3D point, so clipping
    its third coordinate is exact clipping of the 3D polygon.
    """
    head = np.roll(hom, -1, axis=1)
    d0, d1 = hom[..., 2] - near, head[..., 2] - near
    tail_in = d0 >= 0
    crosses = (d0 >= 0) != (d1 >= 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crosses, d0 / (d0 - d1), 0.0)
    cut = hom + t[..., None] * (head - hom)
    points = np.stack([hom, cut], axis=2).reshape(hom.shape[0], -1, 3)
    valid = np.stack([tail_in, crosses], axis=2).reshape(hom.shape[0], -1)
    return points, valid


def project_polygons(hom: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, K, 3) clipped homogeneous points + (F, K) mask -> (F, K, 2) pixel polygons.

    Invalid slots take the nearest valid vertex before them (cyclically):
    repeated vertices add zero-length edges, which the inside test ignores,
    so every row is a plain closed polygon. Returns the polygons and the
    (F,) mask of rows with any vertex in front of the camera.
    """
    k = hom.shape[1]
    any_valid = np.any(valid, axis=1, keepdims=False).astype(bool)
    slot = np.where(valid, np.arange(k), -1)
    last = np.maximum.accumulate(slot, axis=1)
    # Slots before a row's first valid vertex wrap round to its last one.
    last = np.where(last < 0, slot.max(axis=1, keepdims=True), last)
    last = np.where(any_valid[:, None], last, 0)
    picked = np.take_along_axis(hom, last[..., None], axis=1)
    depth = np.where(any_valid[:, None], picked[..., 2], 1.0)
    uv = picked[..., :2] / depth[..., None]
    return uv, any_valid


def _row_intervals(
    polygons: np.ndarray, rows: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixel-centre columns each (F, K, 2) convex polygon covers on each row.

    Returns ``(face, row, first, last)`` (each (M,)): polygon index, index
    into ``rows``, and the first and last covered column (integers as
    float64, unclipped), for the M non-empty (polygon, row) pairs.
    Zero-area polygons (faces seen edge-on) cover nothing.

    On row v, edge k keeps the centres with ``a u + b >= -1e-9`` (its
    half-plane; the tolerance in px^2 lets centres exactly on a shared edge
    count for both faces), a half-line of u; their intersection is one interval.
    """
    polygons = np.asarray(polygons, dtype=np.float64)
    edge = np.roll(polygons, -1, axis=1) - polygons  # (F, K, 2)
    area2 = np.sum(polygons[..., 0] * np.roll(polygons[..., 1], -1, axis=1), axis=1) - np.sum(
        polygons[..., 1] * np.roll(polygons[..., 0], -1, axis=1), axis=1
    )
    faces = np.flatnonzero(np.abs(area2) > 1e-9)
    polygons, edge, orient = polygons[faces], edge[faces], np.sign(area2[faces])
    rows = np.asarray(rows)
    if len(rows) == 0 or len(faces) == 0:
        empty = np.zeros(0)
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), empty, empty
    # Only the rows a polygon's v-extent reaches (widened by a margin, so that a
    # centre on its top or bottom edge is still tested) can hold covered centres.
    lo = np.clip(np.ceil(polygons[..., 1].min(axis=1) - 1e-6) - rows[0], 0, len(rows))
    hi = np.clip(np.floor(polygons[..., 1].max(axis=1) + 1e-6) - rows[0], -1, len(rows) - 1)
    counts = np.maximum(hi - lo + 1, 0).astype(np.int64)
    pair_face = np.repeat(np.arange(len(faces)), counts)  # (M,) face of each (face, row) pair
    starts = np.cumsum(counts) - counts
    pair_row = (lo[pair_face] + np.arange(len(pair_face)) - starts[pair_face]).astype(np.int64)
    v = rows[pair_row].astype(np.float64)[:, None]  # (M, 1)
    p, e, o = polygons[pair_face], edge[pair_face], orient[pair_face, None]
    a = -o * e[..., 1]  # (M, K)
    b = o * (e[..., 0] * (v - p[..., 1]) + e[..., 1] * p[..., 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = (-1e-9 - b) / a
    first = np.ceil(np.where(a > 0, bound, -np.inf).max(axis=1))  # (M,)
    last = np.floor(np.where(a < 0, bound, np.inf).min(axis=1))
    # A horizontal edge (a = 0) keeps the whole row or none of it.
    blocked = np.any((a == 0) & (b < -1e-9), axis=1)
    keep = ~blocked & (first <= last)
    return faces[pair_face[keep]], pair_row[keep], first[keep], last[keep]


def rasterise_polygons(polygons: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Union of (F, K, 2) convex pixel polygons at the pixel centres of a window.

    ``rows`` (R,) and ``cols`` (C,) are the window's consecutive pixel indices;
    a pixel's centre is ``(u, v) = (col, row)``. Returns an (R, C) bool mask,
    True where a centre lies inside or on some polygon; zero-area polygons
    (faces seen edge-on) cover nothing. Scanline: one interval per polygon
    and row (``_row_intervals``), merged through a difference array.
    """
    if len(rows) == 0 or len(cols) == 0 or len(polygons) == 0:
        return np.zeros((len(rows), len(cols)), dtype=bool)
    _, row, first, last = _row_intervals(polygons, rows)
    c0, c1 = int(cols[0]), int(cols[-1])
    first, last = np.maximum(first, c0), np.minimum(last, c1)
    keep = first <= last
    return _union_of_spans(
        row[keep],
        first[keep].astype(np.int64) - c0,
        last[keep].astype(np.int64) - c0,
        (len(rows), len(cols)),
    )


def _union_of_spans(
    row: np.ndarray, first: np.ndarray, last: np.ndarray, shape: tuple[int, int]
) -> np.ndarray:
    """(R, C) bool union of the (M,) inclusive column spans ``first..last`` on rows ``row``
    (all inside the window), merged through a difference array."""
    # bincount rather than np.add.at: the same integer counts, without add.at's per-call cost.
    width = shape[1] + 1
    size = shape[0] * width
    opened = np.bincount(row * width + first, minlength=size)
    closed = np.bincount(row * width + last + 1, minlength=size)
    diff = (opened - closed).reshape(shape[0], width)
    return np.cumsum(diff[:, :-1], axis=1) > 0


def truncation(extent: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    """(N, 4) full projected extents ``u0 v0 u1 v1`` (px) -> (N,) area fraction outside.

    The image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]`` (pixel centres at
    integers). A zero-area extent counts as untruncated when inside.
    """
    height, width = image_hw
    extent = np.asarray(extent, dtype=np.float64).reshape(-1, 4)
    du = extent[:, 2] - extent[:, 0]
    dv = extent[:, 3] - extent[:, 1]
    iu = np.clip(extent[:, 2], -0.5, width - 0.5) - np.clip(extent[:, 0], -0.5, width - 0.5)
    iv = np.clip(extent[:, 3], -0.5, height - 0.5) - np.clip(extent[:, 1], -0.5, height - 0.5)
    # Area ratio as a product of per-axis ratios, so that a degenerate axis does not divide 0/0.
    ru = np.where(du > 0, iu / np.where(du > 0, du, 1.0), 1.0)
    rv = np.where(dv > 0, iv / np.where(dv > 0, dv, 1.0), 1.0)
    return np.clip(1.0 - ru * rv, 0.0, 1.0)


@dataclass(frozen=True)
class Projection:
    """Silhouette polygons of one vehicle: (F, K, 2) pixels and the (4,) full extent."""

    polygons: np.ndarray
    extent: np.ndarray


def project_vehicle(corners_rect: np.ndarray, P2: np.ndarray, near: float) -> Projection | None:
    """(P, 8, 3) part corners (rectified camera frame) -> projected faces, or None if behind."""
    faces = corners_rect[:, _BOX_FACES].reshape(-1, 4, 3)  # (P*6, 4, 3)
    hom = faces @ P2[:, :3].T + P2[:, 3]
    clipped, valid = clip_polygons_near(hom, near)
    polygons, any_valid = project_polygons(clipped, valid)
    if not any_valid.any():
        return None
    keep = polygons[any_valid]
    flat = keep.reshape(-1, 2)
    extent = np.concatenate([flat.min(axis=0), flat.max(axis=0)])
    return Projection(polygons=keep, extent=extent)


def silhouette_window(
    projection_polygons: np.ndarray, extent: np.ndarray, image_hw: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rasterise projected faces inside the image: ``(rows, cols, mask)`` of their window.

    ``extent`` (4,) bounds the polygons (px); the window is the set of pixels
    whose centres lie in it, clipped to the image. ``mask`` (R, C) bool.
    """
    height, width = image_hw
    c_lo = max(int(np.ceil(extent[0])), 0)
    c_hi = min(int(np.floor(extent[2])), width - 1)
    r_lo = max(int(np.ceil(extent[1])), 0)
    r_hi = min(int(np.floor(extent[3])), height - 1)
    rows = np.arange(r_lo, r_hi + 1)
    cols = np.arange(c_lo, c_hi + 1)
    return rows, cols, rasterise_polygons(projection_polygons, rows, cols)


@dataclass(frozen=True)
class GeometricView:
    """What the camera would show of the vehicles, from their shapes alone (no render).

    ``vehicle_id_mask`` (H, W) int64 ``TrafficState`` id per pixel, -1 none;
    ``silhouettes`` maps a state row to its full, unoccluded silhouette
    inside the image: ``(extent, pixels)``, the (4,) projected extent
    ``u_min, v_min, u_max, v_max`` and the pixel count (only rows with pixels).
    """

    vehicle_id_mask: np.ndarray
    silhouettes: dict[int, tuple[np.ndarray, int]]


def geometric_view(
    state: TrafficState,
    camera_from_world: np.ndarray,
    calib: Calibration,
    image_hw: tuple[int, int],
    near_m: float = NEAR_M,
    far_m: float = math.inf,
    parts: np.ndarray | None = None,
) -> GeometricView:
    """The camera's vehicle-id buffer without a render (the oracle's pixel-free path).

    Every non-ego vehicle's exact silhouette (the faces of its part boxes,
    clipped at ``near_m``, projected with ``P2`` and rasterised at the pixel
    centres, as ``ground_truth`` does for the visible fraction) is painted far
    to near, ordered by the depth of its footprint centre in the rectified
    camera frame. The painter's order is exact for cars that do not overlap
    in depth along a line of sight, which holds for vehicles on a road seen
    by a level camera. A vehicle wholly beyond ``far_m`` (the renderer's far
    plane, metres of depth) is not drawn; one straddling it is drawn whole,
    where the renderer cuts it at the plane. ``camera_from_world`` (4, 4) and
    ``calib`` as in ``ground_truth``; ``tests/mcff_gym/test_ground_truth.py``
    compares the result with pybullet's id buffer. ``parts`` (N, P, 2, 3):
    ``car_parts`` of the state's sizes, if already at hand.
    """
    height, width = image_hw
    mask = np.full((height, width), -1, dtype=np.int64)
    ids = np.asarray(state.ids, dtype=np.int64)
    if len(ids) <= 1:
        return GeometricView(mask, {})
    rect_from_world = _rect_from_world(np.asarray(camera_from_world, dtype=np.float64), calib)
    poses = rect_from_world @ world_from_vehicle(state.position_m, state.heading_rad)  # (N, 4, 4)
    if parts is None:
        parts = car_parts(state.length_m, state.width_m, state.height_m)
    parts = np.asarray(parts, dtype=np.float64)  # (N, P, 2, 3)
    local = part_corners(parts)  # (N, P, 8, 3)
    corners = np.einsum("nij,npkj->npki", poses[:, :3, :3], local) + poses[:, None, None, :3, 3]
    depth = corners[..., 2].reshape(len(ids), -1)  # (N, P * 8)
    rows = np.flatnonzero((depth.max(axis=1) > near_m) & (depth.min(axis=1) < far_m))
    rows = rows[rows > 0]
    if len(rows) == 0:
        return GeometricView(mask, {})
    faces = corners[rows][:, :, _BOX_FACES].reshape(len(rows), -1, 4, 3)  # (V, F, 4, 3)
    n_faces = faces.shape[1]
    hom = faces.reshape(-1, 4, 3) @ calib.P2[:, :3].T + calib.P2[:, 3]
    polygons, in_front = project_polygons(*clip_polygons_near(hom, near_m))  # (V F, K, 2)
    owner = np.repeat(np.arange(len(rows)), n_faces)  # (V F,) index into rows
    polygons, owner = polygons[in_front], owner[in_front]
    face, row, first, last = _row_intervals(polygons, np.arange(height))
    first, last = np.maximum(first, 0), np.minimum(last, width - 1)
    keep = first <= last
    face, row = face[keep], row[keep]
    first, last = first[keep].astype(np.int64), last[keep].astype(np.int64)
    # ``owner`` is non-decreasing (faces come vehicle by vehicle) and so are the
    # spans' faces: each vehicle's spans and vertices are one contiguous slice.
    span_owner = owner[face]
    span_bounds = np.searchsorted(span_owner, np.arange(len(rows) + 1))
    vertex_bounds = polygons.shape[1] * np.searchsorted(owner, np.arange(len(rows) + 1))
    flat = polygons.reshape(-1, 2)
    silhouettes: dict[int, tuple[np.ndarray, int]] = {}
    order = np.argsort(-poses[rows, 2, 3], kind="stable")  # far first
    for v in order:
        s0, s1 = span_bounds[v], span_bounds[v + 1]
        if s0 == s1:
            continue
        r, f, la = row[s0:s1], first[s0:s1], last[s0:s1]
        r0, c0 = int(r.min()), int(f.min())
        shape = (int(r.max()) - r0 + 1, int(la.max()) - c0 + 1)
        silhouette = _union_of_spans(r - r0, f - c0, la - c0, shape)
        mask[r0 : r0 + silhouette.shape[0], c0 : c0 + silhouette.shape[1]][silhouette] = ids[
            rows[v]
        ]
        vertices = flat[vertex_bounds[v] : vertex_bounds[v + 1]]
        extent = np.concatenate([vertices.min(axis=0), vertices.max(axis=0)])
        silhouettes[int(rows[v])] = (extent, int(silhouette.sum()))
    return GeometricView(mask, silhouettes)


def _rect_from_world(camera_from_world: np.ndarray, calib: Calibration) -> np.ndarray:
    """(4, 4) world -> rectified camera frame (``R0_rect`` after the camera's pose inverse)."""
    rect = np.eye(4)
    rect[:3, :3] = calib.R0_rect
    return rect @ camera_from_world


def _counts_of(values: np.ndarray, counts: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """(K,) counts of ``keys`` in ``np.unique(..., return_counts=True)``'s output (0: absent)."""
    keys = np.asarray(keys, dtype=np.int64)
    if len(values) == 0:
        return np.zeros(len(keys), dtype=np.int64)
    at = np.minimum(np.searchsorted(values, keys), len(values) - 1)
    return np.where(values[at] == keys, counts[at], 0).astype(np.int64)


def _mask_boxes(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H, W) id mask -> ``(ids (U,), pixels (U,), bbox (U, 4))`` of every id >= 0, ids sorted.

    ``bbox`` float64 ``left, top, right, bottom``: the extreme pixel centres of
    each id (one sort of the shown pixels instead of a full-image scan per id).
    """
    width = mask.shape[1]
    flat = mask.reshape(-1)
    where = np.flatnonzero(flat >= 0)
    if len(where) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, 4))
    values = flat[where]
    order = np.argsort(values, kind="stable")
    values, where = values[order], where[order]
    starts = np.flatnonzero(np.concatenate([[True], values[1:] != values[:-1]]))
    pixels = np.diff(np.append(starts, len(values)))
    r, c = np.divmod(where, width)
    bbox = np.column_stack(
        [
            np.minimum.reduceat(c, starts),
            np.minimum.reduceat(r, starts),
            np.maximum.reduceat(c, starts),
            np.maximum.reduceat(r, starts),
        ]
    ).astype(np.float64)
    return values[starts].astype(np.int64), pixels.astype(np.int64), bbox


def _full_silhouettes(
    corners_rect: np.ndarray, P2: np.ndarray, near: float, image_hw: tuple[int, int]
) -> list[tuple[np.ndarray, int] | None]:
    """(V, P, 8, 3) part corners of V vehicles -> each one's ``(extent (4,), pixels)``, or None.

    Exactly what ``project_vehicle`` then ``silhouette_window`` give vehicle by
    vehicle (None where ``project_vehicle`` does: wholly behind the near
    plane), with every vehicle's faces projected and scanned in one batch:
    the same per-face and per-row arithmetic, the spans then clipped to each
    vehicle's own window and their union counted row by row.
    """
    height, width = image_hw
    n_vehicles = len(corners_rect)
    faces = corners_rect[:, :, _BOX_FACES].reshape(-1, 4, 3)  # (V P 6, 4, 3)
    hom = faces @ P2[:, :3].T + P2[:, 3]
    polygons, in_front = project_polygons(*clip_polygons_near(hom, near))
    owner = np.repeat(np.arange(n_vehicles), len(faces) // max(n_vehicles, 1))[in_front]
    polygons = polygons[in_front]
    out: list[tuple[np.ndarray, int] | None] = [None] * n_vehicles
    if len(polygons) == 0:
        return out
    # Faces come vehicle by vehicle, so each one's are a contiguous slice.
    present = np.flatnonzero(np.bincount(owner, minlength=n_vehicles) > 0)
    starts = np.searchsorted(owner, present)
    lo = np.minimum.reduceat(polygons.min(axis=1), starts)  # (U, 2) u_min, v_min
    hi = np.maximum.reduceat(polygons.max(axis=1), starts)
    extent = np.concatenate([lo, hi], axis=1)  # (U, 4)
    # Each vehicle's window: the pixel centres inside its extent, clipped to the image.
    window = np.full((n_vehicles, 4), [0, -1, 0, -1], dtype=np.int64)  # c_lo c_hi r_lo r_hi
    window[present, 0] = np.maximum(np.ceil(extent[:, 0]), 0)
    window[present, 1] = np.minimum(np.floor(extent[:, 2]), width - 1)
    window[present, 2] = np.maximum(np.ceil(extent[:, 1]), 0)
    window[present, 3] = np.minimum(np.floor(extent[:, 3]), height - 1)
    face, row, first, last = _row_intervals(polygons, np.arange(height))
    vehicle = owner[face]
    w = window[vehicle]
    first, last = np.maximum(first, w[:, 0]), np.minimum(last, w[:, 1])
    keep = (row >= w[:, 2]) & (row <= w[:, 3]) & (first <= last) & (w[:, 0] <= w[:, 1])
    pixels = _union_lengths(vehicle[keep], row[keep], first[keep], last[keep], width, n_vehicles)
    for j, v in enumerate(present):
        out[v] = (extent[j], int(pixels[v]))
    return out


def _union_lengths(
    group: np.ndarray, row: np.ndarray, first: np.ndarray, last: np.ndarray, width: int, n: int
) -> np.ndarray:
    """(n,) pixels covered by the union of each group's inclusive column spans, row by row.

    Spans sorted by (group, row, first); a span adds the columns past the
    running maximum of the ends before it in its (group, row), found with
    one accumulate over keys offset so that rows never mix.
    """
    if len(group) == 0:
        return np.zeros(n, dtype=np.int64)
    first, last = first.astype(np.int64), last.astype(np.int64)
    key = group.astype(np.int64) * (int(row.max()) + 1) + row
    order = np.lexsort((first, key))
    stride = width + 2  # > any column + 1: a key's offset clears every earlier key's ends
    f = first[order] + key[order] * stride
    la = last[order] + key[order] * stride
    reach = np.maximum.accumulate(la)
    before = np.concatenate([[np.iinfo(np.int64).min // 2], reach[:-1]])
    added = np.maximum(la - np.maximum(f, before + 1) + 1, 0)
    return np.bincount(group[order], weights=added, minlength=n).astype(np.int64)


# --- the frame's labels --------------------------------------------------------------


def ground_truth(
    state: TrafficState,
    camera_from_world: np.ndarray,
    calib: Calibration,
    vehicle_id_mask: np.ndarray,
    lidar_vehicle_id: np.ndarray | None,
    min_visible_px: int = MIN_VISIBLE_PX,
    near_m: float = NEAR_M,
    silhouettes: dict[int, tuple[np.ndarray, int]] | None = None,
    parts: np.ndarray | None = None,
) -> GroundTruth:
    """KITTI labels of every non-ego vehicle the camera shows.

    ``state`` the traffic (row 0 the ego, skipped); ``camera_from_world``
    (4, 4) the camera's pose inverse (camera axes x right, y down, z
    forward; ``R0_rect`` of ``calib`` is applied on top); ``calib`` the
    frame's calibration (its ``P2`` projects); ``vehicle_id_mask`` (H, W)
    ``TrafficState`` ids per pixel, -1 for none; ``lidar_vehicle_id`` (M,)
    the id of every LiDAR hit, -1 for ground, or None when no LiDAR was cast
    (``lidar_hits`` are then -1). Rows come in ``state`` order.
    ``silhouettes``: the full silhouettes already rasterised by
    ``geometric_view`` (same ``near_m``), reused instead of recomputed;
    ``parts`` (N, P, 2, 3) ``car_parts`` of the state's sizes, if already at
    hand (they change only when the traffic's vehicles do).
    """
    if min_visible_px < 1:
        raise ValueError(f"min_visible_px must be >= 1, got {min_visible_px}")
    if not near_m > 0:
        raise ValueError(f"near_m must be > 0, got {near_m}")
    mask = np.asarray(vehicle_id_mask)
    if mask.ndim != 2:
        raise ValueError(f"vehicle_id_mask must be (H, W), got {mask.shape}")
    camera_from_world = np.asarray(camera_from_world, dtype=np.float64)
    if camera_from_world.shape != (4, 4):
        raise ValueError(f"camera_from_world must be (4, 4), got {camera_from_world.shape}")
    image_hw = (int(mask.shape[0]), int(mask.shape[1]))
    ids = np.asarray(state.ids, dtype=np.int64)
    if len(ids) <= 1:
        return GroundTruth.empty()

    # Candidates: other vehicles with enough pixels in the mask; one pass over
    # the mask gives every vehicle's pixel count and 2D box.
    shown, shown_px, bbox_of_shown = _mask_boxes(mask)
    hit_ids = hit_counts = np.zeros(0, dtype=np.int64)
    if lidar_vehicle_id is not None:
        lidar_ids = np.asarray(lidar_vehicle_id).reshape(-1)
        hit_ids, hit_counts = np.unique(lidar_ids[lidar_ids >= 0], return_counts=True)
    n_px_all = _counts_of(shown, shown_px, ids)
    rows = np.flatnonzero(n_px_all >= min_visible_px)
    rows = rows[rows > 0]
    if len(rows) == 0:
        return GroundTruth.empty()
    rect_from_world = _rect_from_world(camera_from_world, calib)
    poses = world_from_vehicle(state.position_m, state.heading_rad)[rows]
    if parts is None:
        parts = car_parts(state.length_m, state.width_m, state.height_m)
    parts = np.asarray(parts, dtype=np.float64)[rows]  # (V, P, 2, 3)
    rect_from_vehicle = rect_from_world @ poses  # (V, 4, 4)
    silhouettes = {} if silhouettes is None else silhouettes
    missing = np.array([k for k, row in enumerate(rows) if int(row) not in silhouettes], dtype=int)
    full = dict(zip(rows.tolist(), (silhouettes.get(int(r)) for r in rows), strict=True))
    if len(missing):
        rotation, translation = (
            rect_from_vehicle[missing, None, :3, :3],
            rect_from_vehicle[missing, None, None, :3, 3],
        )
        corners = part_corners(parts[missing]) @ np.swapaxes(rotation, -1, -2) + translation
        for row, value in zip(
            rows[missing].tolist(),
            _full_silhouettes(corners, calib.P2, near_m, image_hw),
            strict=True,
        ):
            full[row] = value
    # A vehicle with no face in front of the near plane has no silhouette (and no label).
    keep = np.array([full[int(r)] is not None for r in rows], dtype=bool)
    rows, parts, rect_from_vehicle = rows[keep], parts[keep], rect_from_vehicle[keep]
    if len(rows) == 0:
        return GroundTruth.empty()
    vids = ids[rows]
    n_px = n_px_all[rows]
    bbox = bbox_of_shown[np.searchsorted(shown, vids)]
    lo = (parts[:, :, 0] - parts[:, :, 1]).min(axis=1)  # (V, 3) tight box, vehicle frame
    hi = (parts[:, :, 0] + parts[:, :, 1]).max(axis=1)
    centre = 0.5 * (lo + hi)
    bottom = np.stack([centre[:, 0], centre[:, 1], lo[:, 2]], axis=1)
    size = hi - lo
    location = (rect_from_vehicle[:, :3, :3] @ bottom[:, :, None])[:, :, 0] + rect_from_vehicle[
        :, :3, 3
    ]
    heading = rect_from_vehicle[:, :3, 0]
    ry = wrap_angle(np.arctan2(-heading[:, 2], heading[:, 0]))
    boxes = np.column_stack([size[:, 2], size[:, 1], size[:, 0], location, ry])
    extent = np.stack([full[int(r)][0] for r in rows])
    full_px = np.array([full[int(r)][1] for r in rows], dtype=np.int64)
    # Rasterisation at the render's pixel centres can differ from the
    # renderer's by an edge pixel: the fraction is capped at 1.
    visible = np.where(full_px > 0, np.minimum(1.0, n_px / np.maximum(full_px, 1)), 1.0)
    if lidar_vehicle_id is None:
        hits = np.full(len(rows), -1, dtype=np.int64)
    else:
        hits = _counts_of(hit_ids, hit_counts, vids)
    truncated = truncation(extent, image_hw)
    occluded = occlusion_level(visible)
    n = len(vids)
    labels = ObjectLabels(
        type=np.full(n, "Car"),
        truncated=truncated,
        occluded=occluded,
        alpha=alpha_from_box(boxes),
        bbox=bbox,
        dimensions=boxes[:, :3],
        location=boxes[:, 3:6],
        rotation_y=boxes[:, 6],
    )
    return GroundTruth(
        labels=labels,
        corners=boxes_to_corners(boxes),
        vehicle_ids=vids.astype(np.int64),
        lidar_hits=hits.astype(np.int64),
        difficulty=difficulty_level(bbox[:, 3] - bbox[:, 1], occluded, truncated, image_hw[0]),
        visible_fraction=visible,
    )
