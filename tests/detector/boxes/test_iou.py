"""IoU against hand-computed areas, a looped clipping reference and invariances."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.boxes.geometry import boxes_to_corners
from detector.boxes.iou import bev_intersection_area, iou_2d, iou_3d, iou_bev


def box(h=1.5, w=2.0, l=4.0, x=0.0, y=1.7, z=20.0, ry=0.0):  # noqa: E741
    return np.array([[h, w, l, x, y, z, ry]], dtype=np.float64)


# ---- a looped reference: Sutherland-Hodgman on one pair ------------------------


def _polygon_area(poly: list[tuple[float, float]]) -> float:
    total = 0.0
    for k in range(len(poly)):
        x0, y0 = poly[k]
        x1, y1 = poly[(k + 1) % len(poly)]
        total += x0 * y1 - x1 * y0
    return abs(total) / 2.0


def _clip(subject: list[tuple[float, float]], clipper: list[tuple[float, float]]):
    # The clipper must be counter-clockwise; its inside is left of each edge.
    out = subject
    for k in range(len(clipper)):
        (ax, ay), (bx, by) = clipper[k], clipper[(k + 1) % len(clipper)]

        def side(p, ax=ax, ay=ay, bx=bx, by=by):
            return (bx - ax) * (p[1] - ay) - (by - ay) * (p[0] - ax)

        pts, out = out, []
        for m in range(len(pts)):
            cur, nxt = pts[m], pts[(m + 1) % len(pts)]
            sc, sn = side(cur), side(nxt)
            if sc >= 0:
                out.append(cur)
            if sc * sn < 0:
                t = sc / (sc - sn)
                out.append((cur[0] + t * (nxt[0] - cur[0]), cur[1] + t * (nxt[1] - cur[1])))
        if not out:
            return []
    return out


def reference_bev_area(a: np.ndarray, b: np.ndarray) -> float:
    """Footprint intersection of two (7,) boxes by polygon clipping, pure Python."""
    polys = []
    for bx in (a, b):
        foot = boxes_to_corners(bx[None])[0, :4][:, [0, 2]]
        poly = [(float(p[0]), float(p[1])) for p in foot]
        x = [p[0] for p in poly]
        z = [p[1] for p in poly]
        signed = sum(x[k] * z[(k + 1) % 4] - x[(k + 1) % 4] * z[k] for k in range(4))
        polys.append(poly if signed > 0 else poly[::-1])
    return _polygon_area(_clip(polys[0], polys[1]))


def random_boxes(rng: np.random.Generator, n: int, spread_m: float = 3.0) -> np.ndarray:
    h = rng.uniform(0.5, 3.0, n)
    w = rng.uniform(0.3, 3.0, n)
    length = rng.uniform(0.3, 6.0, n)
    x = rng.uniform(-spread_m, spread_m, n)
    y = rng.uniform(1.0, 2.5, n)
    z = 20.0 + rng.uniform(-spread_m, spread_m, n)
    ry = rng.uniform(-np.pi, np.pi, n)
    return np.stack([h, w, length, x, y, z, ry], axis=1)


# ---- closed forms ---------------------------------------------------------------


def test_identical_boxes_give_one():
    rng = np.random.default_rng(0)
    boxes = random_boxes(rng, 20)
    np.testing.assert_allclose(np.diag(iou_bev(boxes, boxes)), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.diag(iou_3d(boxes, boxes)), 1.0, atol=1e-12)
    areas = boxes[:, 1] * boxes[:, 2]
    np.testing.assert_allclose(np.diag(bev_intersection_area(boxes, boxes)), areas, rtol=1e-12)


def test_disjoint_boxes_give_zero():
    a = box(x=0.0)
    b = box(x=10.0, ry=0.3)
    assert iou_bev(a, b)[0, 0] == 0.0
    assert iou_3d(a, b)[0, 0] == 0.0
    # Footprints overlap, but one box floats above the other.
    c = box(y=1.7 - 1.5 - 0.1)
    assert iou_bev(a, c)[0, 0] == 1.0
    assert iou_3d(a, c)[0, 0] == 0.0


def test_axis_aligned_overlaps_hand_computed():
    # ry = 0: length along x, width along z. a spans x [-2, 2], z [19, 21].
    a = box()
    b = box(x=1.0, z=20.5)  # x [-1, 3], z [19.5, 21.5] -> 3 x 1.5 = 4.5
    assert bev_intersection_area(a, b)[0, 0] == pytest.approx(4.5, abs=1e-12)
    assert iou_bev(a, b)[0, 0] == pytest.approx(4.5 / (8 + 8 - 4.5), abs=1e-12)
    # ry = pi/2 swaps the footprint axes: length along z.
    c = box(w=1.0, l=6.0, x=0.0, z=22.0, ry=np.pi / 2)  # x [-0.5, 0.5], z [19, 25]
    assert bev_intersection_area(a, c)[0, 0] == pytest.approx(1.0 * 2.0, abs=1e-12)
    # A box inside another.
    d = box(w=1.0, l=1.0, x=0.5)
    assert iou_bev(a, d)[0, 0] == pytest.approx(1.0 / 8.0, abs=1e-12)


def test_square_rotated_45_degrees_is_regular_octagon():
    side = 2.0
    a = box(w=side, l=side)
    b = box(w=side, l=side, ry=np.pi / 4)
    octagon = 2.0 * side**2 * (math.sqrt(2.0) - 1.0)  # inradius side/2
    assert bev_intersection_area(a, b)[0, 0] == pytest.approx(octagon, rel=1e-12)
    assert iou_bev(a, b)[0, 0] == pytest.approx(octagon / (2 * side**2 - octagon), rel=1e-12)


def test_3d_iou_vertical_offsets_hand_computed():
    a = box(h=2.0, y=2.0)  # spans y [0, 2], volume 16
    b = box(h=2.0, y=3.0)  # spans y [1, 3]: overlap 1 m
    assert iou_3d(a, b)[0, 0] == pytest.approx(8.0 / (16 + 16 - 8), abs=1e-12)
    c = box(h=1.0, y=1.5, x=1.0)  # y [0.5, 1.5] inside a's span, bev overlap 3 x 2 = 6
    assert iou_3d(a, c)[0, 0] == pytest.approx(6.0 / (16 + 8 - 6), abs=1e-12)
    d = box(h=2.0, y=4.0)  # y [2, 4]: touching faces
    assert iou_3d(a, d)[0, 0] == 0.0


def test_iou_2d_known_values():
    a = np.array([[0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 2.0, 2.0]])
    b = np.array([[5.0, 5.0, 15.0, 15.0], [20.0, 20.0, 30.0, 30.0], [0.0, 0.0, 10.0, 10.0]])
    expected = np.array([[25.0 / 175.0, 0.0, 1.0], [0.0, 0.0, 4.0 / 100.0]])
    np.testing.assert_allclose(iou_2d(a, b), expected, atol=1e-12)


# ---- against the looped reference ---------------------------------------------


def test_vectorised_agrees_with_sutherland_hodgman():
    rng = np.random.default_rng(42)
    a = random_boxes(rng, 40)
    b = random_boxes(rng, 30)
    got = bev_intersection_area(a, b)
    want = np.array([[reference_bev_area(p, q) for q in b] for p in a])
    assert (want > 0).mean() > 0.3, "the random layout should overlap often"
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_touching_and_collinear_edges():
    # Shared edge line and shared corners exercise the parallel / boundary cases.
    a = box(w=2.0, l=2.0, x=0.0, z=20.0)
    b = box(w=2.0, l=2.0, x=2.0, z=20.0)  # shares the edge x = 1
    c = box(w=2.0, l=2.0, x=1.0, z=20.0)  # half overlap with collinear top/bottom edges
    assert bev_intersection_area(a, b)[0, 0] == pytest.approx(0.0, abs=1e-12)
    assert bev_intersection_area(a, c)[0, 0] == pytest.approx(2.0, abs=1e-12)
    rot = box(w=2.0, l=2.0, ry=np.pi / 2)  # same square, corners permuted
    assert bev_intersection_area(a, rot)[0, 0] == pytest.approx(4.0, abs=1e-12)


def test_rotated_collinear_edges():
    # Sliding a rotated box along its own length keeps two pairs of edges collinear;
    # rounding leaves their cross product ~1e-16, which must count as parallel.
    rng = np.random.default_rng(0)
    n = 400
    ry = rng.uniform(-np.pi, np.pi, n)
    d = rng.uniform(0.1, 1.9, n)
    a = np.column_stack([np.full(n, 1.5), np.full(n, 2.0), np.full(n, 2.0)])
    a = np.column_stack([a, np.full(n, 3.3), np.full(n, 1.7), np.full(n, 20.7), ry])
    b = a.copy()
    b[:, 3] += d * np.cos(ry)
    b[:, 5] -= d * np.sin(ry)
    got = np.array([bev_intersection_area(a[k : k + 1], b[k : k + 1])[0, 0] for k in range(n)])
    np.testing.assert_allclose(got, 2.0 * (2.0 - d), atol=1e-9)


# ---- invariances ----------------------------------------------------------------

_seeds = st.integers(min_value=0, max_value=2**32 - 1)


@settings(max_examples=40, deadline=None)
@given(seed=_seeds)
def test_symmetry(seed):
    rng = np.random.default_rng(seed)
    a = random_boxes(rng, 6)
    b = random_boxes(rng, 5)
    np.testing.assert_allclose(iou_3d(a, b), iou_3d(b, a).T, atol=1e-10)
    np.testing.assert_allclose(iou_bev(a, b), iou_bev(b, a).T, atol=1e-10)


def _move(boxes: np.ndarray, theta: float, shift: np.ndarray) -> np.ndarray:
    # Rotation about camera y: centres by R_y(theta), yaw by + theta.
    c, s = math.cos(theta), math.sin(theta)
    out = boxes.copy()
    out[:, 3] = c * boxes[:, 3] + s * boxes[:, 5] + shift[0]
    out[:, 5] = -s * boxes[:, 3] + c * boxes[:, 5] + shift[2]
    out[:, 4] = boxes[:, 4] + shift[1]
    out[:, 6] = boxes[:, 6] + theta
    return out


@settings(max_examples=40, deadline=None)
@given(
    seed=_seeds,
    theta=st.floats(min_value=-math.pi, max_value=math.pi),
    shift=st.tuples(*[st.floats(min_value=-50, max_value=50)] * 3),
)
def test_invariant_to_common_rotation_and_translation(seed, theta, shift):
    rng = np.random.default_rng(seed)
    a = random_boxes(rng, 6)
    b = random_boxes(rng, 5)
    moved_a = _move(a, theta, np.array(shift))
    moved_b = _move(b, theta, np.array(shift))
    np.testing.assert_allclose(iou_3d(moved_a, moved_b), iou_3d(a, b), atol=1e-9)
    np.testing.assert_allclose(
        bev_intersection_area(moved_a, moved_b), bev_intersection_area(a, b), atol=1e-9
    )


@settings(max_examples=40, deadline=None)
@given(seed=_seeds)
def test_intersection_bounded_by_smaller_footprint(seed):
    rng = np.random.default_rng(seed)
    a = random_boxes(rng, 6)
    b = random_boxes(rng, 5)
    inter = bev_intersection_area(a, b)
    smaller = np.minimum(a[:, None, 1] * a[:, None, 2], b[None, :, 1] * b[None, :, 2])
    assert np.all(inter >= 0) and np.all(inter <= smaller + 1e-12)
    assert np.all(iou_3d(a, b) >= 0) and np.all(iou_3d(a, b) <= 1)
    assert np.all(iou_bev(a, b) >= 0) and np.all(iou_bev(a, b) <= 1)
    corner = rng.uniform(0, 50, (2, 7, 2))
    boxes_2d = np.concatenate([corner, corner + rng.uniform(0, 30, (2, 7, 2))], axis=-1)
    value = iou_2d(boxes_2d[0], boxes_2d[1])
    assert np.all((value >= 0) & (value <= 1))
    np.testing.assert_allclose(value, iou_2d(boxes_2d[1], boxes_2d[0]).T, atol=1e-12)


def test_many_pairs_are_chunked_consistently(monkeypatch):
    import detector.boxes.iou as iou_module

    rng = np.random.default_rng(7)
    a = random_boxes(rng, 30)
    b = random_boxes(rng, 25)
    whole = iou_3d(a, b)
    monkeypatch.setattr(iou_module, "_CHUNK_PAIRS", 7)
    np.testing.assert_array_equal(iou_3d(a, b), whole)


# ---- degenerate inputs and errors ---------------------------------------------


def test_empty_inputs_give_empty_matrices():
    a = random_boxes(np.random.default_rng(1), 3)
    for fn in (iou_bev, iou_3d, bev_intersection_area):
        assert fn(a, np.zeros((0, 7))).shape == (3, 0)
        assert fn(np.zeros((0, 7)), a).shape == (0, 3)
        assert fn(np.zeros((0, 7)), np.zeros((0, 7))).shape == (0, 0)
    assert iou_2d(np.zeros((0, 4)), np.zeros((2, 4))).shape == (0, 2)


def test_zero_size_box_has_zero_iou():
    a = box()
    flat = box(w=0.0)
    assert iou_bev(a, flat)[0, 0] == 0.0
    assert iou_3d(flat, flat)[0, 0] == 0.0


@pytest.mark.parametrize("column", [0, 1, 2])
def test_negative_size_raises_naming_argument(column):
    bad = box()
    bad[0, column] = -1.0
    with pytest.raises(ValueError, match="^b "):
        iou_3d(box(), bad)
    with pytest.raises(ValueError, match="^a "):
        iou_bev(bad, box())


def test_non_finite_and_bad_shapes_raise():
    bad = box()
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="a must be finite"):
        bev_intersection_area(bad, box())
    with pytest.raises(ValueError, match=r"b must have shape \(N, 7\)"):
        iou_3d(box(), np.zeros((2, 6)))
    with pytest.raises(ValueError, match="a needs right >= left"):
        iou_2d(np.array([[5.0, 0.0, 1.0, 1.0]]), np.zeros((1, 4)))
    with pytest.raises(ValueError, match="b must be finite"):
        iou_2d(np.zeros((1, 4)), np.array([[0.0, 0.0, np.inf, 1.0]]))
