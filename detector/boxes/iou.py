"""Exact IoU of image boxes and of rotated 3D boxes (docs/design.md §5).

3D boxes are camera boxes ``h, w, l, x, y, z, ry`` (see ``detector.boxes.geometry``):
upright cuboids whose footprint is a rotated rectangle in the camera's x-z
plane and which span ``y`` in ``[y - h, y]`` (camera y points down). The BEV
overlap is the exact area of the intersection of two footprints (convex
polygon clipping), the 3D overlap that area times the vertical overlap, as
in KITTI's evaluation.
"""

from __future__ import annotations

import numpy as np

from detector.boxes.geometry import check_boxes

_CHUNK_PAIRS = 4096
"""Candidate pairs clipped at once: ~4 kB of temporaries a pair, so a chunk's ~16 MB stay
near the cache (measured ~15% faster than 32k pairs) and memory is set by the (N, M) matrices."""

_EPS = 1e-9
"""Slack (metres, and fraction of an edge) under which a point counts as on a boundary."""

_SIGNS_L = np.array([1.0, 1.0, -1.0, -1.0])
_SIGNS_W = np.array([1.0, -1.0, -1.0, 1.0])


def _check_boxes3d(name: str, boxes: np.ndarray) -> np.ndarray:
    boxes = check_boxes(name, boxes)
    if np.any(boxes[:, :3] < 0):
        raise ValueError(f"{name} sizes h, w, l (columns 0-2) must be >= 0")
    return boxes


def _check_boxes2d(name: str, boxes: np.ndarray) -> np.ndarray:
    array = np.asarray(boxes, dtype=np.float64)
    if array.size == 0:
        array = array.reshape(0, 4)
    if array.ndim != 2 or array.shape[1] != 4:
        raise ValueError(f"{name} must have shape (N, 4), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite")
    if np.any(array[:, 2] < array[:, 0]) or np.any(array[:, 3] < array[:, 1]):
        raise ValueError(f"{name} needs right >= left and bottom >= top")
    return array


def iou_2d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 4) x (M, 4) image boxes ``left, top, right, bottom`` -> (N, M) IoU.

    Areas are continuous (``(right - left) * (bottom - top)``, no KITTI-era
    ``+ 1`` pixel); a pair with zero union has IoU 0.
    """
    a = _check_boxes2d("a", a)
    b = _check_boxes2d("b", b)
    iw = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    ih = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    inter = np.clip(iw, 0.0, None) * np.clip(ih, 0.0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return _ratio(inter, area_a[:, None] + area_b[None, :] - inter)


def _ratio(inter: np.ndarray, union: np.ndarray) -> np.ndarray:
    out = np.zeros_like(inter)
    np.divide(inter, union, out=out, where=union > 0)
    return np.clip(out, 0.0, 1.0)


def _footprint(boxes: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(K, 7) boxes -> (K, 4, 2) bottom corners 0-3 as ``(x, z)`` relative to (K, 2) ``origin``."""
    c = np.cos(boxes[:, 6:7])
    s = np.sin(boxes[:, 6:7])
    u = 0.5 * boxes[:, 2:3] * _SIGNS_L
    v = 0.5 * boxes[:, 1:2] * _SIGNS_W
    x = c * u + s * v + (boxes[:, 3:4] - origin[:, 0:1])
    z = -s * u + c * v + (boxes[:, 5:6] - origin[:, 1:2])
    return np.stack([x, z], axis=-1)


def _cross(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    return p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]


def _pair_areas(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K, 7) x (K, 7) paired boxes -> (K,) footprint intersection areas, m^2.

    The intersection of two convex polygons is the convex hull of the
    vertices of each inside the other and the edge-edge crossings; those
    points, sorted by angle about their centroid, are its vertices in order
    and the shoelace formula gives the area.
    """
    k = len(a)
    # Coordinates relative to b's centre keep the arithmetic near the origin.
    origin = b[:, [3, 5]]
    pa = _footprint(a, origin)  # (K, 4, 2)
    pb = _footprint(b, origin)

    def inside(points: np.ndarray, box: np.ndarray, centre: np.ndarray) -> np.ndarray:
        c = np.cos(box[:, 6:7])
        s = np.sin(box[:, 6:7])
        rx = points[..., 0] - centre[:, 0:1]
        rz = points[..., 1] - centre[:, 1:2]
        u = c * rx - s * rz
        v = s * rx + c * rz
        return (np.abs(u) <= 0.5 * box[:, 2:3] + _EPS) & (np.abs(v) <= 0.5 * box[:, 1:2] + _EPS)

    a_in_b = inside(pa, b, np.zeros((k, 2)))
    b_in_a = inside(pb, a, a[:, [3, 5]] - origin)

    # Edge i of a: p + t r; edge j of b: q + u s; shapes (K, 4, 4).
    p = pa[:, :, None, :]
    r = (np.roll(pa, -1, axis=1) - pa)[:, :, None, :]
    q = pb[:, None, :, :]
    s_vec = (np.roll(pb, -1, axis=1) - pb)[:, None, :, :]
    denom = _cross(r, s_vec)
    qp = q - p
    # Relative test: rounding leaves |r x s| ~ 1e-16 |r||s| on parallel edges,
    # and t, u from such a ratio would be noise.
    parallel = np.abs(denom) <= _EPS * np.hypot(*np.moveaxis(r, -1, 0)) * np.hypot(
        *np.moveaxis(s_vec, -1, 0)
    )
    safe = np.where(parallel, 1.0, denom)
    t = _cross(qp, s_vec) / safe
    u = _cross(qp, r) / safe
    hit = (~parallel) & (t >= -_EPS) & (t <= 1 + _EPS) & (u >= -_EPS) & (u <= 1 + _EPS)
    crossing = (p + t[..., None] * r).reshape(k, 16, 2)

    points = np.concatenate([pa, pb, crossing], axis=1)  # (K, 24, 2)
    valid = np.concatenate([a_in_b, b_in_a, hit.reshape(k, 16)], axis=1)
    count = valid.sum(axis=1)
    centroid = (points * valid[..., None]).sum(axis=1) / np.maximum(count, 1)[:, None]
    rel = points - centroid[:, None, :]
    # A pseudo-angle in [-2, 2], monotone in arctan2(dz, dx) and cheaper to compute.
    spread = np.abs(rel[..., 0]) + np.abs(rel[..., 1])
    pseudo = np.copysign(1.0 - rel[..., 0] / np.where(spread > 0, spread, 1.0), rel[..., 1])
    angle = np.where(valid, pseudo, np.inf)
    order = np.argsort(angle, axis=1)
    ring = np.take_along_axis(rel, order[..., None], axis=1)
    ring_valid = np.take_along_axis(valid, order, axis=1)
    # Unused slots repeat the first vertex, so they add zero-length edges.
    ring = np.where(ring_valid[..., None], ring, ring[:, :1, :])
    area = 0.5 * np.abs(_cross(ring, np.roll(ring, -1, axis=1)).sum(axis=1))
    return np.where(count >= 3, area, 0.0)


def _intersection(a: np.ndarray, b: np.ndarray, candidate: np.ndarray) -> np.ndarray:
    """(N, 7) x (M, 7) validated boxes, (N, M) bool pairs worth clipping -> (N, M) areas."""
    radius_a = 0.5 * np.hypot(a[:, 1], a[:, 2])
    radius_b = 0.5 * np.hypot(b[:, 1], b[:, 2])
    dx = a[:, None, 3] - b[None, :, 3]
    dz = a[:, None, 5] - b[None, :, 5]
    # Footprints lie inside their circumscribed circles: apart circles, no overlap.
    reach = radius_a[:, None] + radius_b[None, :] + _EPS
    candidate = candidate & (dx * dx + dz * dz <= reach * reach)
    out = np.zeros(candidate.shape)
    rows, cols = np.nonzero(candidate)
    for start in range(0, len(rows), _CHUNK_PAIRS):
        i = rows[start : start + _CHUNK_PAIRS]
        j = cols[start : start + _CHUNK_PAIRS]
        out[i, j] = _pair_areas(a[i], b[j])
    area_a = a[:, 1] * a[:, 2]
    area_b = b[:, 1] * b[:, 2]
    # Rounding can leave the clipped area a hair above the smaller footprint.
    return np.minimum(out, np.minimum(area_a[:, None], area_b[None, :]))


def bev_intersection_area(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 7) x (M, 7) camera boxes -> (N, M) footprint intersection areas in the x-z plane, m^2."""
    a = _check_boxes3d("a", a)
    b = _check_boxes3d("b", b)
    return _intersection(a, b, np.ones((len(a), len(b)), dtype=bool))


def iou_bev(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 7) x (M, 7) camera boxes -> (N, M) exact rotated IoU of their x-z footprints."""
    a = _check_boxes3d("a", a)
    b = _check_boxes3d("b", b)
    inter = _intersection(a, b, np.ones((len(a), len(b)), dtype=bool))
    area_a = a[:, 1] * a[:, 2]
    area_b = b[:, 1] * b[:, 2]
    return _ratio(inter, area_a[:, None] + area_b[None, :] - inter)


def iou_3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 7) x (M, 7) camera boxes -> (N, M) exact 3D IoU.

    ``intersection = bev_area * max(0, min(y_a, y_b) - max(y_a - h_a, y_b - h_b))``
    over ``h_a w_a l_a + h_b w_b l_b - intersection``; pairs with no vertical
    overlap are never clipped.
    """
    a = _check_boxes3d("a", a)
    b = _check_boxes3d("b", b)
    bottom = np.minimum(a[:, None, 4], b[None, :, 4])
    top = np.maximum(a[:, None, 4] - a[:, None, 0], b[None, :, 4] - b[None, :, 0])
    overlap_h = np.clip(bottom - top, 0.0, None)
    inter = _intersection(a, b, overlap_h > 0) * overlap_h
    vol_a = a[:, 0] * a[:, 1] * a[:, 2]
    vol_b = b[:, 0] * b[:, 1] * b[:, 2]
    return _ratio(inter, vol_a[:, None] + vol_b[None, :] - inter)
