"""Rendering: colours land on projected corners, clipping, bird's-eye orientation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.boxes.geometry import boxes_to_corners
from detector.frames import Calibration, Detections
from mcff_gym.rendering import (
    BOUND_RGB,
    CLEAR_RGB,
    EGO_RGB,
    GT_RGB,
    PRED_RGB,
    BevView,
    bev_detections,
    box_footprints,
    clear_bands,
    clip_segments_near,
    clip_segments_rect,
    compose_frame,
    draw_bev_panel,
    draw_camera_overlay,
    ego_to_bev_pixels,
    render_scene,
)
from mcff_gym.sensing.rig import RigConfig, ego_from_camera

W, H = 416, 128
F_PX = 250.0
GREY = 128


def _calib() -> Calibration:
    p2 = np.zeros((3, 4))
    p2[:, :3] = [[F_PX, 0.0, W / 2], [0.0, F_PX, H / 2], [0.0, 0.0, 1.0]]
    return Calibration(P2=p2, R0_rect=np.eye(3), Tr_velo_to_cam=np.eye(4)[:3])


def _image() -> np.ndarray:
    return np.full((H, W, 3), GREY, dtype=np.uint8)


def _box(x: float, z: float, ry: float = 0.0) -> np.ndarray:
    # h, w, l, x, y, z, ry: a car on a road 1.65 m below the camera.
    return np.array([[1.5, 1.8, 4.0, x, 1.65, z, ry]])


def _corner_pixels(corners: np.ndarray, scale: int = 1) -> np.ndarray:
    pts = corners.reshape(-1, 3)
    uv = F_PX * pts[:, :2] / pts[:, 2:3] + np.array([W / 2, H / 2])
    return uv * scale + 0.5 * (scale - 1)


def _has_colour_near(image: np.ndarray, uv: np.ndarray, colour: tuple[int, int, int]) -> bool:
    col, row = int(round(uv[0])), int(round(uv[1]))
    window = image[max(0, row - 1) : row + 2, max(0, col - 1) : col + 2].reshape(-1, 3)
    return bool(np.any(np.all(window == colour, axis=1)))


@pytest.mark.parametrize("scale", [1, 2])
def test_corner_pixels_carry_their_colours(scale: int) -> None:
    # Four boxes apart in the image: u spans about 58-125, 180-236, 263-319, 333-383 px.
    gt = boxes_to_corners(_box(-7.0, 15.0))
    det = boxes_to_corners(_box(0.0, 20.0, 0.3))
    lower = boxes_to_corners(_box(6.0, 18.0))
    upper = boxes_to_corners(_box(12.0, 20.0))
    out = draw_camera_overlay(_image(), _calib(), gt, det, lower, upper, scale=scale)
    assert out.shape == (H * scale, W * scale, 3) and out.dtype == np.uint8
    for corners, colour, others in (
        (gt, GT_RGB, (PRED_RGB, BOUND_RGB)),
        (det, PRED_RGB, (GT_RGB, BOUND_RGB)),
        (lower, BOUND_RGB, (GT_RGB, PRED_RGB)),
        (upper, BOUND_RGB, (GT_RGB, PRED_RGB)),
    ):
        for uv in _corner_pixels(corners, scale):
            assert _has_colour_near(out, uv, colour), (uv, colour)
            assert not any(_has_colour_near(out, uv, other) for other in others)


def test_overlay_leaves_the_input_untouched_and_empty_sets_draw_nothing() -> None:
    image = _image()
    out = draw_camera_overlay(image, _calib(), None, np.zeros((0, 8, 3)), None, None)
    np.testing.assert_array_equal(out, image)
    draw_camera_overlay(image, _calib(), boxes_to_corners(_box(0.0, 10.0)), None, None, None)
    assert np.all(image == GREY)


def test_boxes_behind_the_camera_are_not_drawn() -> None:
    behind = boxes_to_corners(np.concatenate([_box(0.0, -8.0), _box(3.0, -0.2)]))
    out = draw_camera_overlay(_image(), _calib(), behind, behind, behind, behind)
    np.testing.assert_array_equal(out, _image())


def test_box_straddling_the_near_plane_draws_only_its_front() -> None:
    straddling = boxes_to_corners(_box(-1.0, 0.5, np.pi / 2))
    assert straddling[..., 2].min() < 0 < straddling[..., 2].max()
    out = draw_camera_overlay(_image(), _calib(), straddling, None, None, None)
    changed = np.any(out != GREY, axis=2)
    assert changed.any()
    assert np.all(out[changed] == GT_RGB)


def test_near_clipping_cuts_at_the_plane() -> None:
    # From z = -1 to z = 1 at x = 0.2: the cut lies at z = near, x = 0.2.
    start = np.array([[0.2, 0.0, -1.0]])
    end = np.array([[0.2, 0.0, 1.0]])
    uv0, uv1, visible = clip_segments_near(start, end, _calib().P2, near_m=0.1)
    assert visible.tolist() == [True]
    np.testing.assert_allclose(uv0[0], [F_PX * 0.2 / 0.1 + W / 2, H / 2])
    np.testing.assert_allclose(uv1[0], [F_PX * 0.2 + W / 2, H / 2])
    _, _, hidden = clip_segments_near(-end, -end - 1.0, _calib().P2)
    assert hidden.tolist() == [False]


def test_rect_clipping_keeps_crossing_and_drops_outside_segments() -> None:
    start = np.array([[-50.0, 5.0], [20.0, -5.0], [3.0, 3.0]])
    end = np.array([[50.0, 5.0], [30.0, -1.0], [4.0, 4.0]])
    a, b, keep = clip_segments_rect(start, end, 10.0, 10.0)
    assert keep.tolist() == [True, False, True]
    np.testing.assert_allclose(a[0], [0.0, 5.0])
    np.testing.assert_allclose(b[0], [10.0, 5.0])
    np.testing.assert_allclose(np.stack([a[2], b[2]]), [[3.0, 3.0], [4.0, 4.0]])


@settings(max_examples=25, deadline=None)
@given(
    boxes=st.lists(
        st.tuples(
            st.floats(-30, 30), st.floats(-40, 80), st.floats(-np.pi, np.pi), st.integers(0, 2)
        ),
        min_size=0,
        max_size=6,
    )
)
def test_overlay_only_ever_paints_the_three_colours(
    boxes: list[tuple[float, float, float, int]],
) -> None:
    sets: list[list[np.ndarray]] = [[], [], []]
    for x, z, ry, which in boxes:
        sets[which].append(boxes_to_corners(_box(x, z, ry))[0])
    gt, det, bound = (np.array(s).reshape(-1, 8, 3) for s in sets)
    out = draw_camera_overlay(_image(), _calib(), gt, det, bound, bound)
    changed = out[np.any(out != GREY, axis=2)]
    palette = np.array([GT_RGB, PRED_RGB, BOUND_RGB])
    assert np.all(np.any(np.all(changed[:, None] == palette[None], axis=2), axis=1))


def test_bev_pixel_mapping_closed_form() -> None:
    view = BevView(forward_m=60.0, backward_m=15.0, half_width_m=12.0, text_width_px=0)
    px = ego_to_bev_pixels(np.array([[60.0, 12.0], [-15.0, -12.0], [0.0, 0.0]]), view, 300)
    mpp = 75.0 / 300
    np.testing.assert_allclose(px, [[0.0, 0.0], [24.0 / mpp, 300.0], [12.0 / mpp, 60.0 / mpp]])
    assert view.map_width_px(300) == round(24.0 / mpp)


def test_box_footprints_rotate_with_yaw() -> None:
    boxes = np.array([[10.0, 2.0, 0.5, 4.0, 2.0, 1.5, np.pi / 2]])
    fp = box_footprints(boxes)[0]
    # Turned by 90 degrees the 4 m length runs along y, the 2 m width along x.
    np.testing.assert_allclose(np.ptp(fp, axis=0), [2.0, 4.0], atol=1e-12)
    np.testing.assert_allclose(fp.mean(axis=0), [10.0, 2.0])


def _mask_rows_cols(panel: np.ndarray, colour: tuple[int, int, int]) -> tuple[float, float]:
    rows, cols = np.nonzero(np.all(panel == colour, axis=2))
    assert len(rows) > 0, colour
    return float(rows.mean()), float(cols.mean())


def test_bev_object_ahead_is_above_and_left_is_left() -> None:
    view = BevView(text_width_px=0)
    ahead_left = np.array([[30.0, 5.0, 0.8, 4.5, 1.8, 1.5, 0.0]])
    panel = draw_bev_panel(ahead_left, None, None, None, None, None, height_px=300, view=view)
    assert panel.shape == (300, view.map_width_px(300), 3)
    gt_row, gt_col = _mask_rows_cols(panel, GT_RGB)
    ego_row, ego_col = _mask_rows_cols(panel, EGO_RGB)
    assert gt_row < ego_row - 20
    assert gt_col < ego_col - 5
    behind = np.array([[-10.0, 0.0, 0.8, 4.5, 1.8, 1.5, 0.0]])
    panel = draw_bev_panel(behind, None, None, None, None, None, height_px=300, view=view)
    assert _mask_rows_cols(panel, GT_RGB)[0] > ego_row


def test_bev_draws_detections_and_readouts() -> None:
    det = box_footprints(np.array([[20.0, -3.0, 0.8, 4.5, 1.8, 1.5, 0.1]]))
    args = (None, det, det - 0.8, det + 0.8, np.array([0.4]), np.array([1.6]))
    panel = draw_bev_panel(*args, height_px=256)
    empty = draw_bev_panel(None, None, None, None, None, None, height_px=256)
    assert panel.shape == empty.shape
    _mask_rows_cols(panel, PRED_RGB)
    _mask_rows_cols(panel, BOUND_RGB)
    map_w = BevView().map_width_px(256)
    # The read-out column lists one more line (the object) than the empty scene.
    ink = np.any(panel[:, map_w:] < 100, axis=2).any(axis=1).sum()
    ink_empty = np.any(empty[:, map_w:] < 100, axis=2).any(axis=1).sum()
    assert ink > ink_empty
    with pytest.raises(ValueError, match="nmi"):
        draw_bev_panel(None, det, det, det, np.zeros(2), np.zeros(1))


def test_bev_detections_moves_the_bottom_corners() -> None:
    corners = boxes_to_corners(_box(1.0, 20.0, 0.2))
    dets = Detections(
        boxes=_box(1.0, 20.0, 0.2),
        corners=corners,
        lower=corners - 0.5,
        upper=corners + 0.5,
        bbox=np.zeros((1, 4)),
        score=np.ones(1),
        nmi=np.array([0.7]),
        mau=np.array([1.0]),
    )
    transform = ego_from_camera(RigConfig())
    ego = bev_detections(dets, transform)
    # Camera z (forward) is ego x, camera x (right) is ego -y.
    np.testing.assert_allclose(ego.footprint[0, :, 0], corners[0, :4, 2] + 0.27)
    np.testing.assert_allclose(ego.footprint[0, :, 1], -corners[0, :4, 0])
    np.testing.assert_allclose(ego.lower_footprint[0, :, 0], corners[0, :4, 2] - 0.5 + 0.27)
    for view in (BevView(), BevView(half_width_m=12.2)):
        frame = render_scene(_image(), _calib(), corners, dets, None, transform, view=view)
        assert frame.shape[0] == 2 * H and frame.shape[1] > 2 * W
        # Even sizes, as H.264 in yuv420p needs.
        assert frame.shape[0] % 2 == 0 and frame.shape[1] % 2 == 0


def test_compose_frame_layouts() -> None:
    cam = np.full((10, 20, 3), 7, np.uint8)
    bev = np.full((14, 5, 3), 9, np.uint8)
    side = compose_frame(cam, bev)
    assert side.shape == (14, 25, 3)
    assert (
        np.all(side[:10, :20] == 7) and np.all(side[:, 20:] == 9) and np.all(side[10:, :20] == 255)
    )
    stack = compose_frame(cam, bev, layout="stack")
    assert stack.shape == (24, 20, 3)
    assert np.all(stack[10:, :5] == 9) and np.all(stack[10:, 5:] == 255)
    with pytest.raises(ValueError, match="layout"):
        compose_frame(cam, bev, layout="grid")  # type: ignore[arg-type]


def test_clear_bands_closed_form() -> None:
    bands = clear_bands(np.array([4.0, 0.0, -4.0]), 4.0, np.array([10.0, 0.0, np.nan]), 0.27)
    np.testing.assert_allclose(
        bands, [[0.27, 10.27, 2.0, 6.0], [0.27, 0.27, -2.0, 2.0], [0.27, 0.27, -6.0, -2.0]]
    )
    with pytest.raises(ValueError, match="3 entries"):
        clear_bands(np.zeros(3), 4.0, np.zeros(2))


def test_bev_fills_each_lane_from_the_ego_to_its_clear_range() -> None:
    view = BevView(forward_m=80.0, backward_m=10.0, half_width_m=12.0, text_width_px=0)
    height = 360  # 0.25 m per pixel
    ranges = np.array([0.0, 20.0, 60.0, 40.0, 0.0])
    bands = clear_bands(np.array([8.0, 4.0, 0.0, -4.0, -8.0]), 4.0, ranges)
    panel = draw_bev_panel(
        None, None, None, None, None, None, height_px=height, view=view, clear=bands
    )
    plain = draw_bev_panel(None, None, None, None, None, None, height_px=height, view=view)
    changed = np.any(panel != plain, axis=2)
    # The grid and the ego are drawn over the bands: only band pixels change.
    assert changed.any() and np.all(panel[changed] == CLEAR_RGB)

    def filled(x_m: float, y_m: float) -> bool:
        col, row = ego_to_bev_pixels(np.array([x_m, y_m]), view, height)
        return bool(np.all(panel[int(row), int(col)] == CLEAR_RGB))

    # Inside each band (between grid lines, off the ego), and not past its range.
    assert filled(15.0, 4.0) and not filled(25.0, 4.0)  # left lane: 20 m
    assert filled(55.0, 0.0) and not filled(65.0, 0.0)  # ego lane: 60 m
    assert filled(35.0, -4.0) and not filled(45.0, -4.0)  # right lane: 40 m
    assert not filled(5.0, 8.0) and not filled(5.0, -8.0)  # ranges 0: nothing drawn
    # Only the bands changed pixels: none behind the ego or beside the lanes.
    rows, cols = np.nonzero(changed)
    top_row = ego_to_bev_pixels(np.array([60.0, 0.0]), view, height)[1]
    assert rows.min() >= int(top_row) - 1
    left_col = ego_to_bev_pixels(np.array([0.0, 6.0]), view, height)[0]
    right_col = ego_to_bev_pixels(np.array([0.0, -6.0]), view, height)[0]
    assert cols.min() >= int(left_col) - 1 and cols.max() <= int(right_col) + 1
