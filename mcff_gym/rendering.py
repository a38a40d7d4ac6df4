"""Pictures of what the detector saw: the paper's Fig. 3 and a bird's-eye panel.

Pure numpy geometry plus PIL drawing (no pybullet, no pygame), so the same
pictures come out of ``MCFFDriveEnv.render()``, ``mcff demo`` and the examples.

Colours follow the paper's Fig. 3 in both panels:

- ground truth: black (:data:`GT_RGB`);
- predicted (mean) boxes: green (:data:`PRED_RGB`);
- calibrated uncertainty bounds: purple (:data:`BOUND_RGB`): the lower and
  the upper corner sets, each drawn as a box wireframe (camera) or footprint
  (bird's eye).

Draw order is bounds, then predictions, then ground truth, so the ground truth
stays visible where lines overlap. Under all of them the bird's-eye panel
fills the certified clear range of each lane (:data:`CLEAR_RGB`, pale green):
a band one lane wide from the camera forward to the lane's range (see
:func:`clear_bands`), beneath the distance grid.

Frames: camera-frame inputs are KITTI's rectified camera frame (x right, y
down, z forward, metres; corners in the devkit's order, see
:mod:`detector.boxes.geometry`); bird's-eye inputs are in the ego frame (x forward,
y left, z up, metres, origin at the ego's footprint centre). In the bird's-eye
panel forward is up and left is left, as a driver sees the road.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from detector.frames import Calibration, Detections

GT_RGB = (0, 0, 0)
"""Ground-truth boxes (the paper's Fig. 3: black)."""
PRED_RGB = (0, 200, 0)
"""Predicted mean boxes (green)."""
BOUND_RGB = (160, 32, 240)
"""Lower and upper uncertainty corner sets (purple)."""
EGO_RGB = (40, 90, 220)
"""The ego's own footprint in the bird's-eye panel."""
CLEAR_RGB = (190, 232, 190)
"""Fill of the certified clear range bands in the bird's-eye panel."""
BEV_BACKGROUND_RGB = (232, 232, 232)
BEV_GRID_RGB = (205, 205, 205)
TEXT_RGB = (20, 20, 20)
NEAR_PLANE_M = 0.1
"""Homogeneous depth (metres) at which box edges are cut before projection."""

# The 12 edges of a box in the devkit's corner order: bottom ring, top ring, pillars.
BOX_EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]]
)


def _corners(name: str, value: np.ndarray | None) -> np.ndarray:
    array = np.zeros((0, 8, 3)) if value is None else np.asarray(value, dtype=np.float64)
    if array.size == 0:
        array = array.reshape(0, 8, 3)
    if array.ndim != 3 or array.shape[1:] != (8, 3):
        raise ValueError(f"{name} must have shape (N, 8, 3), got {array.shape}")
    return array


def _image(name: str, rgb: np.ndarray) -> np.ndarray:
    array = np.asarray(rgb)
    if array.ndim != 3 or array.shape[2] != 3 or array.dtype != np.uint8:
        raise ValueError(f"{name} must be (H, W, 3) uint8, got {array.shape} {array.dtype}")
    return array


# --- camera panel ----------------------------------------------------------------------


def clip_segments_near(
    start: np.ndarray, end: np.ndarray, P2: np.ndarray, near_m: float = NEAR_PLANE_M
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cut (M, 3) camera-frame segments at homogeneous depth ``near_m`` and project them.

    The projection ``P2 [X; 1]`` is linear in ``X``, so cutting its third
    coordinate is exact 3D clipping against the near plane. Returns the (M, 2)
    pixel start and end points ``u, v`` and the (M,) mask of segments with any
    part in front of the plane (the rest hold NaN). Non-finite input segments
    count as invisible.
    """
    P2 = np.asarray(P2, dtype=np.float64)
    a = np.asarray(start, dtype=np.float64) @ P2[:, :3].T + P2[:, 3]
    b = np.asarray(end, dtype=np.float64) @ P2[:, :3].T + P2[:, 3]
    da, db = a[:, 2] - near_m, b[:, 2] - near_m
    finite = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    visible = finite & ((da >= 0) | (db >= 0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(visible & ((da < 0) != (db < 0)), da / (da - db), 0.0)
    cut = a + t[:, None] * (b - a)
    a = np.where((da < 0)[:, None], cut, a)
    b = np.where((db < 0)[:, None], cut, b)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv_a = a[:, :2] / a[:, 2:3]
        uv_b = b[:, :2] / b[:, 2:3]
    nan = np.full_like(uv_a, np.nan)
    return (
        np.where(visible[:, None], uv_a, nan),
        np.where(visible[:, None], uv_b, nan),
        visible,
    )


def clip_segments_rect(
    start: np.ndarray, end: np.ndarray, width: float, height: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Liang-Barsky clipping of (M, 2) pixel segments to ``[0, width] x [0, height]``.

    Keeps drawing cost bounded: a box edge just past the near plane projects
    to pixels millions of px away. Returns clipped start, end and the (M,)
    mask of segments that meet the rectangle.
    """
    p0 = np.asarray(start, dtype=np.float64)
    d = np.asarray(end, dtype=np.float64) - p0
    p = np.stack([-d[:, 0], d[:, 0], -d[:, 1], d[:, 1]], axis=1)  # (M, 4)
    q = np.stack([p0[:, 0], width - p0[:, 0], p0[:, 1], height - p0[:, 1]], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = q / p
    t0 = np.max(np.where(p < 0, ratio, 0.0), axis=1)
    t1 = np.min(np.where(p > 0, ratio, 1.0), axis=1)
    parallel_outside = np.any((p == 0) & (q < 0), axis=1)
    keep = np.isfinite(p0).all(axis=1) & np.isfinite(d).all(axis=1)
    keep &= ~parallel_outside & (t0 <= t1)
    return p0 + t0[:, None] * d, p0 + t1[:, None] * d, keep


def _draw_wireframes(
    draw: ImageDraw.ImageDraw,
    corners: np.ndarray,
    P2: np.ndarray,
    scale: int,
    size: tuple[int, int],
    colour: tuple[int, int, int],
    line_px: int,
) -> None:
    if len(corners) == 0:
        return
    start = corners[:, BOX_EDGES[:, 0]].reshape(-1, 3)
    end = corners[:, BOX_EDGES[:, 1]].reshape(-1, 3)
    uv0, uv1, visible = clip_segments_near(start, end, P2)
    # Pixel centre (u, v) of the source image is the centre of its scale x scale block.
    offset = 0.5 * (scale - 1)
    uv0, uv1 = uv0[visible] * scale + offset, uv1[visible] * scale + offset
    uv0, uv1, inside = clip_segments_rect(uv0, uv1, size[0] - 1, size[1] - 1)
    for a, b in zip(uv0[inside], uv1[inside], strict=True):
        draw.line([(float(a[0]), float(a[1])), (float(b[0]), float(b[1]))], colour, line_px)


def draw_camera_overlay(
    rgb: np.ndarray,
    calib: Calibration,
    gt_corners: np.ndarray | None,
    det_corners: np.ndarray | None,
    lower: np.ndarray | None,
    upper: np.ndarray | None,
    *,
    scale: int = 1,
    line_px: int = 1,
) -> np.ndarray:
    """The paper's Fig. 3: the camera image with box wireframes.

    ``rgb`` (H, W, 3) uint8; ``gt_corners`` (N, 8, 3) black, ``det_corners``
    (K, 8, 3) green, ``lower`` and ``upper`` (K, 8, 3) purple, all in the
    rectified camera frame (metres; None or empty draws nothing). The image is
    enlarged ``scale`` times (nearest pixel) before drawing, so thin lines stay
    legible on a small sensor image. Edges are cut at the near plane, so boxes
    beside or behind the camera draw only their visible part, or nothing.
    Returns a new (H * scale, W * scale, 3) uint8 array; the input is untouched.
    """
    image = _image("rgb", rgb)
    if isinstance(scale, bool) or not isinstance(scale, int) or scale < 1:
        raise ValueError(f"scale must be an integer >= 1, got {scale!r}")
    if isinstance(line_px, bool) or not isinstance(line_px, int) or line_px < 1:
        raise ValueError(f"line_px must be an integer >= 1, got {line_px!r}")
    big = np.repeat(np.repeat(image, scale, axis=0), scale, axis=1) if scale > 1 else image
    canvas = Image.fromarray(np.ascontiguousarray(big))
    draw = ImageDraw.Draw(canvas)
    size = canvas.size
    for corners, colour in (
        (_corners("lower", lower), BOUND_RGB),
        (_corners("upper", upper), BOUND_RGB),
        (_corners("det_corners", det_corners), PRED_RGB),
        (_corners("gt_corners", gt_corners), GT_RGB),
    ):
        _draw_wireframes(draw, corners, calib.P2, scale, size, colour, line_px)
    return np.asarray(canvas, dtype=np.uint8).copy()


# --- bird's-eye panel -------------------------------------------------------------------


@dataclass(frozen=True)
class BevView:
    """The ego-frame window of the bird's-eye panel and its read-out column."""

    forward_m: float = 80.0
    """Distance shown ahead of the ego, metres, > 0."""
    backward_m: float = 10.0
    """Distance shown behind the ego, metres, >= 0."""
    half_width_m: float = 12.0
    """Distance shown to either side, metres, > 0."""
    text_width_px: int = 190
    """Width of the MAU / NMI read-out column right of the map, pixels, >= 0."""
    grid_m: float = 10.0
    """Spacing of the distance grid, metres, > 0."""

    def __post_init__(self) -> None:
        for name in ("forward_m", "half_width_m", "grid_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"BevView.{name} must be finite and > 0, got {value}")
        if not (np.isfinite(self.backward_m) and self.backward_m >= 0):
            raise ValueError(f"BevView.backward_m must be finite and >= 0, got {self.backward_m}")
        if (
            isinstance(self.text_width_px, bool)
            or not isinstance(self.text_width_px, int)
            or self.text_width_px < 0
        ):
            raise ValueError(
                f"BevView.text_width_px must be an integer >= 0, got {self.text_width_px!r}"
            )

    def metres_per_px(self, height_px: int) -> float:
        return (self.forward_m + self.backward_m) / height_px

    def map_width_px(self, height_px: int) -> int:
        return max(1, round(2.0 * self.half_width_m / self.metres_per_px(height_px)))


def ego_to_bev_pixels(xy: np.ndarray, view: BevView, height_px: int) -> np.ndarray:
    """(..., 2) ego-frame points ``x, y`` (metres) -> (..., 2) panel pixels ``col, row``.

    Forward (+x) is up, left (+y) is left; the ego sits ``backward_m`` above the
    bottom edge, centred across.
    """
    xy = np.asarray(xy, dtype=np.float64)
    mpp = view.metres_per_px(height_px)
    col = (view.half_width_m - xy[..., 1]) / mpp
    row = (view.forward_m - xy[..., 0]) / mpp
    return np.stack([col, row], axis=-1)


def box_footprints(boxes_ego: np.ndarray) -> np.ndarray:
    """(N, 7) ego-frame boxes ``x, y, z, l, w, h, yaw`` -> (N, 4, 2) footprint corners ``x, y``.

    Counter-clockwise from the front-left corner; yaw about z from +x (metres, radians).
    """
    boxes = np.asarray(boxes_ego, dtype=np.float64)
    if boxes.size == 0:
        boxes = boxes.reshape(0, 7)
    if boxes.ndim != 2 or boxes.shape[1] != 7:
        raise ValueError(f"boxes_ego must have shape (N, 7), got {boxes.shape}")
    half_l, half_w = 0.5 * boxes[:, 3:4], 0.5 * boxes[:, 4:5]
    local_x = half_l * np.array([1.0, -1.0, -1.0, 1.0])
    local_y = half_w * np.array([1.0, 1.0, -1.0, -1.0])
    c, s = np.cos(boxes[:, 6:7]), np.sin(boxes[:, 6:7])
    x = boxes[:, 0:1] + c * local_x - s * local_y
    y = boxes[:, 1:2] + s * local_x + c * local_y
    return np.stack([x, y], axis=-1)


def clear_bands(
    lane_centre_y_m: np.ndarray,
    lane_width_m: float,
    clear_range_m: np.ndarray,
    start_x_m: float = 0.0,
) -> np.ndarray:
    """(L,) lane centres (ego-frame y, metres, left positive) and ranges -> (L, 4) bands.

    Each band is the ego-frame rectangle ``x_near, x_far, y_min, y_max``
    (metres): one lane wide about its centre, from ``start_x_m`` (the camera's
    forward position: the range is measured from the camera) forward by the
    lane's clear range, along the ego's x (the corridors run along the
    camera's optical axis). A range of 0 gives an empty band (``x_far = x_near``).
    """
    y = np.asarray(lane_centre_y_m, dtype=np.float64).reshape(-1)
    r = np.asarray(clear_range_m, dtype=np.float64).reshape(-1)
    if len(r) != len(y):
        raise ValueError(f"clear_range_m must have {len(y)} entries like the lanes, got {len(r)}")
    r = np.clip(np.nan_to_num(r, nan=0.0), 0.0, None)
    half = 0.5 * float(lane_width_m)
    return np.stack([np.full_like(y, start_x_m), start_x_m + r, y - half, y + half], axis=1)


class BevDetections(NamedTuple):
    """Detections' footprints in the ego frame, for :func:`draw_bev_panel`.

    ``footprint``, ``lower_footprint``, ``upper_footprint`` (K, 4, 2) metres:
    the bottom faces (corners 0-3) of the mean, lower and upper corner sets;
    ``nmi`` (K,) raw NMI; ``mau`` (K,) metres.
    """

    footprint: np.ndarray
    lower_footprint: np.ndarray
    upper_footprint: np.ndarray
    nmi: np.ndarray
    mau: np.ndarray


def bev_detections(detections: Detections, ego_from_camera: np.ndarray) -> BevDetections:
    """Camera-frame :class:`Detections` -> :class:`BevDetections` through a (4, 4) transform.

    The lower and upper corner sets are moved as points, so the purple
    footprints are where the bound corners lie, not re-sorted per ego axis.
    """
    t = np.asarray(ego_from_camera, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"ego_from_camera must have shape (4, 4), got {t.shape}")

    def bottom(corners: np.ndarray) -> np.ndarray:
        return (corners[:, :4] @ t[:3, :3].T + t[:3, 3])[..., :2]

    return BevDetections(
        footprint=bottom(detections.corners),
        lower_footprint=bottom(detections.lower),
        upper_footprint=bottom(detections.upper),
        nmi=detections.nmi.copy(),
        mau=detections.mau.copy(),
    )


def _footprints(name: str, value: np.ndarray | None) -> np.ndarray:
    array = np.zeros((0, 4, 2)) if value is None else np.asarray(value, dtype=np.float64)
    if array.size == 0:
        array = array.reshape(0, 4, 2)
    if array.ndim != 3 or array.shape[1:] != (4, 2):
        raise ValueError(f"{name} must have shape (K, 4, 2), got {array.shape}")
    return array


def _font(size_px: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=size_px)
    except (TypeError, ValueError, OSError):
        # Pillow without FreeType has only its fixed bitmap font.
        return ImageFont.load_default()


def _polygon(
    draw: ImageDraw.ImageDraw, pixels: np.ndarray, colour: tuple[int, int, int], line_px: int
) -> None:
    if not np.all(np.isfinite(pixels)):
        return
    # Far-off points would make PIL walk millions of pixels; the view never needs them.
    pixels = np.clip(pixels, -1e4, 1e4)
    points = [(float(c), float(r)) for c, r in pixels]
    draw.line([*points, points[0]], colour, line_px)


def _scene_lines(nmi: np.ndarray, mau: np.ndarray) -> list[str]:
    if len(nmi) == 0:
        return ["scene: 0 objects", "MAU  -", "NMI  -"]
    return [
        f"scene: {len(nmi)} objects",
        f"MAU  {float(np.mean(mau)):.2f} m",
        f"NMI  {float(np.mean(np.clip(nmi, 0.0, 1.0))):.2f}",
    ]


def draw_bev_panel(
    gt_boxes_ego: np.ndarray | None,
    det_footprints: np.ndarray | None,
    lower_footprints: np.ndarray | None,
    upper_footprints: np.ndarray | None,
    nmi: np.ndarray | None,
    mau: np.ndarray | None,
    *,
    ego_size_m: tuple[float, float] = (4.5, 1.8),
    height_px: int = 256,
    view: BevView | None = None,
    line_px: int = 1,
    clear: np.ndarray | None = None,
) -> np.ndarray:
    """Bird's-eye panel: boxes around the ego plus MAU / NMI read-outs.

    ``gt_boxes_ego`` (N, 7) ``x, y, z, l, w, h, yaw`` (the env's
    ``info["gt_boxes"]``) in black; ``det_footprints`` (K, 4, 2) ego-frame
    ``x, y`` corners in green, ``lower_footprints`` / ``upper_footprints``
    (K, 4, 2) in purple (see :func:`bev_detections`); ``nmi`` (K,) raw,
    shown clipped to [0, 1]; ``mau`` (K,) metres. The ego ``(length, width)``
    metres is drawn in blue at the origin. Each detection is numbered on the
    map, nearest first, and listed with its distance, MAU and NMI in the
    read-out column under the scene means. ``clear`` (L, 4) ego-frame bands
    ``x_near, x_far, y_min, y_max`` (:func:`clear_bands`) are filled in
    :data:`CLEAR_RGB` under everything else, and their lengths
    ``x_far - x_near`` listed, left lane first. Returns (height_px, W, 3) uint8 with
    ``W = view.map_width_px(height_px) + view.text_width_px``.
    """
    view = BevView() if view is None else view
    if isinstance(height_px, bool) or not isinstance(height_px, int) or height_px < 16:
        raise ValueError(f"height_px must be an integer >= 16, got {height_px!r}")
    gt = box_footprints(np.zeros((0, 7)) if gt_boxes_ego is None else gt_boxes_ego)
    det = _footprints("det_footprints", det_footprints)
    low = _footprints("lower_footprints", lower_footprints)
    up = _footprints("upper_footprints", upper_footprints)
    k = len(det)
    nmi_k = np.zeros(0) if nmi is None else np.asarray(nmi, dtype=np.float64).reshape(-1)
    mau_k = np.zeros(0) if mau is None else np.asarray(mau, dtype=np.float64).reshape(-1)
    for name, array in (
        ("lower_footprints", low),
        ("upper_footprints", up),
        ("nmi", nmi_k),
        ("mau", mau_k),
    ):
        if len(array) != k:
            raise ValueError(f"{name} must have {k} rows like det_footprints, got {len(array)}")

    bands = np.zeros((0, 4)) if clear is None else np.asarray(clear, dtype=np.float64)
    if bands.size == 0:
        bands = bands.reshape(0, 4)
    if bands.ndim != 2 or bands.shape[1] != 4:
        raise ValueError(f"clear must have shape (L, 4), got {bands.shape}")

    map_w = view.map_width_px(height_px)
    canvas = Image.new("RGB", (map_w + view.text_width_px, height_px), BEV_BACKGROUND_RGB)
    draw = ImageDraw.Draw(canvas)
    font = _font(max(8, min(14, height_px // 22)))

    for x_near, x_far, y_min, y_max in bands:
        if not (np.all(np.isfinite([x_near, x_far, y_min, y_max])) and x_far > x_near):
            continue
        # (x_far, y_max) is the top-left pixel corner, (x_near, y_min) the bottom-right.
        corner = ego_to_bev_pixels(np.array([[x_far, y_max], [x_near, y_min]]), view, height_px)
        if corner[0, 0] >= map_w or corner[1, 0] < 0 or corner[0, 1] >= height_px:
            continue  # wholly outside the map (the ego sits inside it, so never behind)
        corner = np.clip(corner, 0.0, [map_w - 1, height_px - 1])
        draw.rectangle(
            [float(corner[0, 0]), float(corner[0, 1]), float(corner[1, 0]), float(corner[1, 1])],
            fill=CLEAR_RGB,
        )

    # Distance grid, so that the eye can read gaps in metres.
    for x_m in np.arange(-view.backward_m, view.forward_m + 1e-9, view.grid_m):
        row = float(ego_to_bev_pixels(np.array([x_m, 0.0]), view, height_px)[1])
        draw.line([(0.0, row), (float(map_w - 1), row)], BEV_GRID_RGB, 1)

    def pixels(xy: np.ndarray) -> np.ndarray:
        return ego_to_bev_pixels(xy, view, height_px)

    for footprints, colour in ((low, BOUND_RGB), (up, BOUND_RGB), (det, PRED_RGB), (gt, GT_RGB)):
        for footprint in footprints:
            _polygon(draw, pixels(footprint), colour, line_px)
    ego_l, ego_w = ego_size_m
    ego = box_footprints(np.array([[0.0, 0.0, 0.0, ego_l, ego_w, 1.5, 0.0]]))[0]
    draw.polygon([(float(c), float(r)) for c, r in pixels(ego)], fill=EGO_RGB)

    centres = det.mean(axis=1) if k else np.zeros((0, 2))
    order = np.argsort(np.linalg.norm(centres, axis=1), kind="stable")
    for rank, i in enumerate(order, start=1):
        col, row = pixels(det[i]).max(axis=0)
        if np.isfinite(col) and np.isfinite(row) and 0 <= col < map_w and 0 <= row < height_px:
            draw.text((float(col) + 2.0, float(row) - 10.0), str(rank), TEXT_RGB, font=font)

    if view.text_width_px > 0:
        draw.rectangle([map_w, 0, map_w + view.text_width_px - 1, height_px - 1], (250, 250, 250))
        lines = _scene_lines(nmi_k, mau_k)
        if len(bands):
            ranges = " ".join(f"{max(0.0, b[1] - b[0]):.0f}" for b in bands)
            lines.append(f"clear m  {ranges}")
        lines.append("")
        for rank, i in enumerate(order, start=1):
            distance = float(np.linalg.norm(centres[i]))
            shown_nmi = float(np.clip(nmi_k[i], 0.0, 1.0))
            lines.append(f"{rank:>2}  {distance:5.1f} m  MAU {mau_k[i]:4.2f}  NMI {shown_nmi:.2f}")
        line_h = font.getbbox("Ag")[3] + 2 if hasattr(font, "getbbox") else 12
        for j, text in enumerate(lines):
            y = 3 + j * line_h
            if y + line_h > height_px:
                break
            draw.text((map_w + 4, y), text, TEXT_RGB, font=font)
    return np.asarray(canvas, dtype=np.uint8).copy()


# --- composition -------------------------------------------------------------------------


def compose_frame(
    camera_panel: np.ndarray,
    bev_panel: np.ndarray,
    layout: Literal["side", "stack"] = "side",
    background_rgb: tuple[int, int, int] = (255, 255, 255),
) -> np.ndarray:
    """Two (H, W, 3) uint8 panels side by side (``"side"``) or stacked (``"stack"``).

    The smaller panel is padded with ``background_rgb`` (top-left aligned), not
    resized, so no pixel of either panel is resampled.
    """
    cam = _image("camera_panel", camera_panel)
    bev = _image("bev_panel", bev_panel)
    if layout == "side":
        height = max(cam.shape[0], bev.shape[0])
        out = np.empty((height, cam.shape[1] + bev.shape[1], 3), dtype=np.uint8)
        out[:] = background_rgb
        out[: cam.shape[0], : cam.shape[1]] = cam
        out[: bev.shape[0], cam.shape[1] :] = bev
    elif layout == "stack":
        width = max(cam.shape[1], bev.shape[1])
        out = np.empty((cam.shape[0] + bev.shape[0], width, 3), dtype=np.uint8)
        out[:] = background_rgb
        out[: cam.shape[0], : cam.shape[1]] = cam
        out[cam.shape[0] :, : bev.shape[1]] = bev
    else:
        raise ValueError(f"layout must be 'side' or 'stack', got {layout!r}")
    return out


def render_scene(
    rgb: np.ndarray,
    calib: Calibration,
    gt_corners: np.ndarray | None,
    detections: Detections,
    gt_boxes_ego: np.ndarray | None,
    ego_from_camera: np.ndarray,
    *,
    scale: int = 2,
    ego_size_m: tuple[float, float] = (4.5, 1.8),
    view: BevView | None = None,
    layout: Literal["side", "stack"] = "side",
    clear: np.ndarray | None = None,
) -> np.ndarray:
    """One env frame: :func:`draw_camera_overlay` beside :func:`draw_bev_panel`.

    ``rgb`` (H, W, 3) uint8 camera image; ``gt_corners`` (N, 8, 3) ground-truth
    corners in the camera frame (e.g. ``boxes_to_corners(frame.labels.boxes)``);
    ``detections`` in the camera frame; ``gt_boxes_ego`` (M, 7) ego-frame boxes
    ``x, y, z, l, w, h, yaw`` (``info["gt_boxes"]``); ``ego_from_camera`` (4, 4)
    (``mcff_gym.sensing.rig.ego_from_camera``); ``clear`` (L, 4) the clear-range
    bands (:func:`clear_bands`) or None. The bird's-eye panel is as tall as the
    enlarged camera image (at least 160 px, so its read-outs stay legible).
    Returns (H', W', 3) uint8 with even ``H'`` and ``W'`` (padded white), which
    H.264 video in yuv420p (``RecordVideo``'s MP4) requires.
    """
    camera_panel = draw_camera_overlay(
        rgb,
        calib,
        gt_corners,
        detections.corners,
        detections.lower,
        detections.upper,
        scale=scale,
    )
    bev_dets = bev_detections(detections, ego_from_camera)
    bev_panel = draw_bev_panel(
        gt_boxes_ego,
        bev_dets.footprint,
        bev_dets.lower_footprint,
        bev_dets.upper_footprint,
        bev_dets.nmi,
        bev_dets.mau,
        ego_size_m=ego_size_m,
        height_px=max(160, camera_panel.shape[0]),
        view=view,
        clear=clear,
    )
    frame = compose_frame(camera_panel, bev_panel, layout=layout)
    pad = ((0, frame.shape[0] % 2), (0, frame.shape[1] % 2), (0, 0))
    return np.pad(frame, pad, constant_values=255) if any(p[1] for p in pad) else frame
