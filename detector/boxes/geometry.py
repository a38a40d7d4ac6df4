"""Box geometry in KITTI's frames (docs/design.md §1): corners, fitting, transforms.

A *camera box* is the (N, 7) array ``h, w, l, x, y, z, ry`` of
``ObjectLabels.boxes``: size in metres, ``(x, y, z)`` the centre of the bottom
face in the rectified camera frame (x right, y down, z forward), ``ry`` the yaw
about the camera's y axis in radians. The box's length axis points along
``(cos ry, 0, -sin ry)`` and its width axis along ``(sin ry, 0, cos ry)``.

A *LiDAR box* is OpenPCDet's (N, 7) ``x, y, z, l, w, h, yaw``: ``(x, y, z)``
the box *centre* in the LiDAR frame (x forward, y left, z up), ``yaw`` about z,
counter-clockwise from +x, the length axis along ``(cos yaw, sin yaw, 0)``.

Corner order is the KITTI devkit's ``computeBox3D``: in the object frame
``x = l/2 [1, 1, -1, -1, 1, 1, -1, -1]``, ``y = -h [0, 0, 0, 0, 1, 1, 1, 1]``,
``z = w/2 [1, -1, -1, 1, 1, -1, -1, 1]``, then rotated by ``ry`` and shifted to
``(x, y, z)``::

               7 -------- 4           camera frame (y down):
              /|         /|
             6 -------- 5 .              z (forward)
             | |        | |             /
             . 3 -------- 0            o---- x (right)
             |/         |/             |
             2 -------- 1              y (down)

    bottom face 0-1-2-3 (y = y_box), top face 4-5-6-7 (y = y_box - h);
    corner k + 4 lies straight above corner k; the length edges 3->0, 2->1,
    7->4, 6->5 point along +x_object (heading), the width edges 1->0, 2->3,
    5->4, 6->7 along +z_object.
"""

from __future__ import annotations

import numpy as np

from detector.frames import Calibration

_CORNER_SIGNS_X = np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=np.float64)
_CORNER_SIGNS_Z = np.array([1, -1, -1, 1, 1, -1, -1, 1], dtype=np.float64)
_CORNER_TOP = np.array([0, 0, 0, 0, 1, 1, 1, 1], dtype=np.float64)

# Edges as (tail, head) corner indices, grouped by the object axis they run along.
_LENGTH_EDGES = (np.array([3, 2, 7, 6]), np.array([0, 1, 4, 5]))
_WIDTH_EDGES = (np.array([1, 2, 5, 6]), np.array([0, 3, 4, 7]))
_HEIGHT_EDGES = (np.array([0, 1, 2, 3]), np.array([4, 5, 6, 7]))

# The 12 edges of a box, for clipping against the camera's near plane.
_ALL_EDGES = (
    np.array([0, 1, 2, 3, 4, 5, 6, 7, 0, 1, 2, 3]),
    np.array([1, 2, 3, 0, 5, 6, 7, 4, 4, 5, 6, 7]),
)


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles (any shape, radians) wrapped to [-pi, pi)."""
    out = np.mod(np.asarray(angle, dtype=np.float64) + np.pi, 2.0 * np.pi) - np.pi
    # np.mod can round a tiny negative up to exactly 2 pi, which lands on +pi.
    return np.where(out >= np.pi, out - 2.0 * np.pi, out)


def check_boxes(name: str, boxes: np.ndarray) -> np.ndarray:
    """(N, 7) boxes as float64, or ValueError naming ``name`` if misshapen or non-finite."""
    array = np.asarray(boxes, dtype=np.float64)
    if array.size == 0:
        array = array.reshape(0, 7)
    if array.ndim != 2 or array.shape[1] != 7:
        raise ValueError(f"{name} must have shape (N, 7), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite")
    return array


def _check_camera_sizes(name: str, boxes: np.ndarray) -> None:
    if np.any(boxes[:, :3] < 0):
        raise ValueError(f"{name} sizes h, w, l (columns 0-2) must be >= 0")


def boxes_to_corners(boxes: np.ndarray) -> np.ndarray:
    """(N, 7) camera boxes -> (N, 8, 3) corners in the rectified camera frame, metres.

    Corner order and layout as in the module docstring (KITTI ``computeBox3D``).
    """
    boxes = check_boxes("boxes", boxes)
    _check_camera_sizes("boxes", boxes)
    h, w, length = boxes[:, 0:1], boxes[:, 1:2], boxes[:, 2:3]
    x_obj = 0.5 * length * _CORNER_SIGNS_X  # (N, 8)
    y_obj = -h * _CORNER_TOP
    z_obj = 0.5 * w * _CORNER_SIGNS_Z
    c = np.cos(boxes[:, 6:7])
    s = np.sin(boxes[:, 6:7])
    # Rotation about camera y: [[c, 0, s], [0, 1, 0], [-s, 0, c]].
    x = c * x_obj + s * z_obj + boxes[:, 3:4]
    y = y_obj + boxes[:, 4:5]
    z = -s * x_obj + c * z_obj + boxes[:, 5:6]
    return np.stack([x, y, z], axis=-1)


def corners_to_boxes(corners: np.ndarray) -> np.ndarray:
    """Fit (N, 7) camera boxes to (N, 8, 3) possibly noisy corners in KITTI order.

    Least-squares style estimates for an upright box: the centre is the mean
    of the 8 corners; the yaw comes from the summed length-edge vectors plus
    the width-edge vectors turned by -90 degrees (in the x-z plane), so that
    longer, better-determined edges weigh more; ``l``, ``w``, ``h`` are the
    mean lengths of the four edges along each axis. The bottom-face centre is
    the centre shifted down (+y) by ``h / 2``. Inverts ``boxes_to_corners``
    exactly (to rounding) on noiseless corners, with yaw in [-pi, pi).
    """
    corners = np.asarray(corners, dtype=np.float64)
    if corners.size == 0:
        corners = corners.reshape(0, 8, 3)
    if corners.ndim != 3 or corners.shape[1:] != (8, 3):
        raise ValueError(f"corners must have shape (N, 8, 3), got {corners.shape}")
    if not np.all(np.isfinite(corners)):
        raise ValueError("corners must be finite")
    length_vec = corners[:, _LENGTH_EDGES[1]] - corners[:, _LENGTH_EDGES[0]]  # (N, 4, 3)
    width_vec = corners[:, _WIDTH_EDGES[1]] - corners[:, _WIDTH_EDGES[0]]
    height_vec = corners[:, _HEIGHT_EDGES[0]] - corners[:, _HEIGHT_EDGES[1]]
    length = np.linalg.norm(length_vec, axis=-1).mean(axis=1)
    width = np.linalg.norm(width_vec, axis=-1).mean(axis=1)
    height = np.linalg.norm(height_vec, axis=-1).mean(axis=1)
    # Heading (cos ry, -sin ry) in (x, z); the width axis (sin ry, cos ry)
    # turned by -90 degrees, (w_z, -w_x), is the same heading.
    head_x = length_vec[..., 0].sum(axis=1) + width_vec[..., 2].sum(axis=1)
    head_z = length_vec[..., 2].sum(axis=1) - width_vec[..., 0].sum(axis=1)
    ry = wrap_angle(np.arctan2(-head_z, head_x))
    centre = corners.mean(axis=1)
    bottom_y = centre[:, 1] + 0.5 * height
    return np.stack(
        [height, width, length, centre[:, 0], bottom_y, centre[:, 2], ry], axis=1
    ).reshape(-1, 7)


def boxes_lidar_to_camera(boxes_lidar: np.ndarray, calib: Calibration) -> np.ndarray:
    """(N, 7) LiDAR boxes ``x, y, z, l, w, h, yaw`` -> (N, 7) camera boxes.

    The centre goes through ``calib.lidar_to_rect`` and drops by ``h / 2``
    along camera +y to the bottom face. The yaw is read from the heading
    vector transformed into the camera frame and projected onto its x-z plane,
    so a calibration whose axes are not exactly KITTI's permutation (real
    KITTI is tilted by ~1e-2 rad) is handled; with the exact permutation this
    is ``ry = -yaw - pi / 2``. The box stays upright in the target frame: a
    tilt between LiDAR z and camera -y is not representable and is dropped.
    """
    boxes_lidar = check_boxes("boxes_lidar", boxes_lidar)
    if np.any(boxes_lidar[:, 3:6] < 0):
        raise ValueError("boxes_lidar sizes l, w, h (columns 3-5) must be >= 0")
    length, width, height, yaw = (boxes_lidar[:, k] for k in (3, 4, 5, 6))
    centre = calib.lidar_to_rect(boxes_lidar[:, :3])
    heading_lidar = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)
    heading = heading_lidar @ calib.velo_to_rect[:3, :3].T
    ry = wrap_angle(np.arctan2(-heading[:, 2], heading[:, 0]))
    bottom_y = centre[:, 1] + 0.5 * height
    return np.stack(
        [height, width, length, centre[:, 0], bottom_y, centre[:, 2], ry], axis=1
    ).reshape(-1, 7)


def boxes_camera_to_lidar(boxes: np.ndarray, calib: Calibration) -> np.ndarray:
    """(N, 7) camera boxes -> (N, 7) LiDAR boxes ``x, y, z, l, w, h, yaw``.

    Inverse of ``boxes_lidar_to_camera``: the box centre (bottom face raised by
    ``h / 2``) goes through ``calib.rect_to_lidar``; the yaw is that of the
    heading ``(cos ry, 0, -sin ry)`` rotated into the LiDAR frame, projected
    onto its x-y plane, wrapped to [-pi, pi).
    """
    boxes = check_boxes("boxes", boxes)
    _check_camera_sizes("boxes", boxes)
    height, width, length, ry = (boxes[:, k] for k in (0, 1, 2, 6))
    centre_cam = boxes[:, 3:6].copy()
    centre_cam[:, 1] -= 0.5 * height
    centre = calib.rect_to_lidar(centre_cam)
    heading_cam = np.stack([np.cos(ry), np.zeros_like(ry), -np.sin(ry)], axis=1)
    heading = heading_cam @ calib.rect_to_velo[:3, :3].T
    yaw = wrap_angle(np.arctan2(heading[:, 1], heading[:, 0]))
    return np.concatenate([centre, np.stack([length, width, height, yaw], axis=1)], axis=1).reshape(
        -1, 7
    )


def project_corners(corners: np.ndarray, P2: np.ndarray) -> np.ndarray:
    """(..., 8, 3) camera-frame points -> (..., 8, 2) pixels ``u, v`` through (3, 4) ``P2``.

    Works on any (..., 3) array. Points at or behind the image plane (homogeneous
    depth <= 0) get NaN pixels, as ``Calibration.rect_to_image`` does.
    """
    pts = np.asarray(corners, dtype=np.float64)
    P2 = np.asarray(P2, dtype=np.float64)
    if pts.shape[-1:] != (3,):
        raise ValueError(f"corners must have shape (..., 3), got {pts.shape}")
    if P2.shape != (3, 4):
        raise ValueError(f"P2 must have shape (3, 4), got {P2.shape}")
    hom = pts @ P2[:, :3].T + P2[:, 3]
    depth = hom[..., 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = hom[..., :2] / depth
    return np.where(depth > 0, uv, np.nan)


def corners_to_bbox2d(
    corners: np.ndarray,
    P2: np.ndarray,
    image_hw: tuple[int, int] | None = None,
    near_m: float = 0.1,
) -> np.ndarray:
    """(N, 8, 3) camera-frame corners -> (N, 4) image boxes ``left, top, right, bottom``, px.

    The box is the extent of the projected cuboid after clipping it at the
    plane of homogeneous depth ``near_m`` (metres): a box partly behind the
    camera projects to the corners in front plus the points where its 12 edges
    cross that plane, not to the front corners alone. With ``image_hw =
    (height, width)`` the result is clipped to ``[0, width - 1] x [0, height -
    1]``. Rows wholly behind the near plane are NaN.
    """
    corners = np.asarray(corners, dtype=np.float64)
    if corners.size == 0:
        corners = corners.reshape(0, 8, 3)
    if corners.ndim != 3 or corners.shape[1:] != (8, 3):
        raise ValueError(f"corners must have shape (N, 8, 3), got {corners.shape}")
    if not near_m > 0:
        raise ValueError(f"near_m must be > 0, got {near_m}")
    P2 = np.asarray(P2, dtype=np.float64)
    if P2.shape != (3, 4):
        raise ValueError(f"P2 must have shape (3, 4), got {P2.shape}")
    hom = corners @ P2[:, :3].T + P2[:, 3]  # (N, 8, 3), depth in [..., 2]
    tail, head = hom[:, _ALL_EDGES[0]], hom[:, _ALL_EDGES[1]]  # (N, 12, 3)
    d0, d1 = tail[..., 2], head[..., 2]
    crosses = (d0 - near_m) * (d1 - near_m) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crosses, (near_m - d0) / (d1 - d0), 0.0)
    cut = tail + t[..., None] * (head - tail)
    points = np.concatenate([hom, cut], axis=1)  # (N, 20, 3)
    valid = np.concatenate([hom[..., 2] >= near_m, crosses], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = points[..., :2] / points[..., 2:3]
    lo = np.where(valid[..., None], uv, np.inf).min(axis=1)
    hi = np.where(valid[..., None], uv, -np.inf).max(axis=1)
    bbox = np.concatenate([lo, hi], axis=1)
    bbox[~valid.any(axis=1)] = np.nan
    if image_hw is not None:
        height, width = image_hw
        if height <= 0 or width <= 0:
            raise ValueError(f"image_hw must be positive (height, width), got {image_hw}")
        bbox[:, [0, 2]] = np.clip(bbox[:, [0, 2]], 0.0, width - 1.0)
        bbox[:, [1, 3]] = np.clip(bbox[:, [1, 3]], 0.0, height - 1.0)
    return bbox


def points_in_boxes(points: np.ndarray, boxes: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
    """(P, 3) camera-frame points x (N, 7) camera boxes -> (P, N) bool, inside or on the box.

    ``margin_m`` (metres, may be negative) grows every face outwards.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.size == 0:
        pts = pts.reshape(0, 3)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must have shape (P, 3), got {pts.shape}")
    boxes = check_boxes("boxes", boxes)
    _check_camera_sizes("boxes", boxes)
    if not np.isfinite(margin_m):
        raise ValueError(f"margin_m must be finite, got {margin_m}")
    rel = pts[:, None, :3] - boxes[None, :, 3:6]  # (P, N, 3)
    c = np.cos(boxes[:, 6])
    s = np.sin(boxes[:, 6])
    # Object coordinates: R(ry)^T applied to the offset.
    u = c * rel[..., 0] - s * rel[..., 2]
    v = s * rel[..., 0] + c * rel[..., 2]
    dy = rel[..., 1]
    return (
        (np.abs(u) <= 0.5 * boxes[:, 2] + margin_m)
        & (np.abs(v) <= 0.5 * boxes[:, 1] + margin_m)
        & (dy <= margin_m)
        & (dy >= -boxes[:, 0] - margin_m)
    )


def alpha_from_box(boxes: np.ndarray) -> np.ndarray:
    """(N, 7) camera boxes -> (N,) KITTI observation angle ``ry - arctan2(x, z)`` in [-pi, pi)."""
    boxes = check_boxes("boxes", boxes)
    return wrap_angle(boxes[:, 6] - np.arctan2(boxes[:, 3], boxes[:, 5]))
