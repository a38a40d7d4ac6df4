"""KITTI AP against hand-computed devkit values and its ignore rules."""

from __future__ import annotations

import numpy as np
import pytest

from detector.frames import ObjectLabels
from detector.metrics.kitti_eval import (
    DIFFICULTIES,
    EvalConfig,
    evaluate,
    evaluate_folder,
    get_thresholds,
)


def labels(
    rows: list[dict],
    with_score: bool = False,
) -> ObjectLabels:
    """Rows of dicts with ``x, z`` (box centre), optional type/bbox/occ/trunc/score/h_px."""
    if not rows:
        return ObjectLabels.empty(with_score=with_score)
    n = len(rows)
    bbox = np.zeros((n, 4))
    for i, r in enumerate(rows):
        left = r.get("u", 100.0 * i)
        top = 100.0
        bbox[i] = [left, top, left + 80.0, top + r.get("h_px", 60.0)]
    return ObjectLabels(
        type=np.array([r.get("type", "Car") for r in rows]),
        truncated=np.array([r.get("trunc", 0.0) for r in rows]),
        occluded=np.array([r.get("occ", 0) for r in rows]),
        alpha=np.zeros(n),
        bbox=bbox,
        dimensions=np.tile([1.5, 1.6, 3.9], (n, 1)),
        location=np.array([[r.get("x", 0.0), 1.6, r.get("z", 20.0)] for r in rows]),
        rotation_y=np.zeros(n),
        score=np.array([r["score"] for r in rows]) if with_score else None,
    )


def single_frames(n_gt: int, tp_scores: list[float], fp_scores: list[float]):
    """One easy car per frame; TPs on frames 0.., FPs as far-away boxes in frame 0."""
    gt = [labels([{"x": 0.0}]) for _ in range(n_gt)]
    dets: list[list[dict]] = [[] for _ in range(n_gt)]
    for i, s in enumerate(tp_scores):
        dets[i].append({"x": 0.0, "score": s})
    for j, s in enumerate(fp_scores):
        # Far in z and shifted in the image: overlaps nothing in any metric.
        dets[0].append({"x": 10.0 * (j + 1), "z": 60.0, "u": 1000.0 + 100 * j, "score": s})
    return gt, [labels(d, with_score=True) for d in dets]


def ap(result, metric: str, difficulty: str = "easy", positions: str = "R40") -> float:
    return result.to_dict()[f"Car_{metric}/{difficulty}_{positions}"]


def test_perfect_detections_give_100_everywhere():
    rng = np.random.default_rng(0)
    gt, dt = [], []
    for _ in range(60):
        # One easy, one moderate-only and one hard-only car per frame.
        rows = [
            {"x": -6.0, "h_px": 60.0, "u": 0.0},
            {"x": 0.0, "h_px": 30.0, "occ": 1, "u": 200.0},
            {"x": 6.0, "h_px": 30.0, "occ": 2, "trunc": 0.4, "u": 400.0},
        ]
        gt.append(labels(rows))
        dt.append(labels([dict(r, score=float(rng.uniform())) for r in rows], with_score=True))
    result = evaluate(gt, dt)
    values = result.to_dict()
    assert len(values) == 3 * 3 * 2
    assert all(v == pytest.approx(100.0) for v in values.values()), values
    assert list(result.metrics["3d"].num_gt) == [60, 120, 180]


def test_hand_built_case_at_recall_positions():
    """80 valid cars: 40 TPs, 20 FPs scored between the 20th and 21st TP.

    get_thresholds keeps TP number 1 and then every second one (recall 2j/80 =
    j/40 at entry j), so entry j of the curve has 2j TPs (j >= 1). For j <= 10
    no FP scores above the threshold: precision 1. For 11 <= j <= 20 all 20
    FPs do: precision 2j / (2j + 20), increasing in j, so interpolated it is
    40/60 = 2/3 there. Entries 21..40 are 0.
    R40 = (10 * 1 + 10 * 2/3) / 40 = 5/12; R11 = entries 0,4,8 (=1) and
    12,16,20 (=2/3): (3 + 2) / 11 = 5/11.
    """
    tp_scores = list(np.linspace(0.99, 0.80, 20)) + list(np.linspace(0.49, 0.30, 20))
    fp_scores = list(np.linspace(0.70, 0.60, 20))
    gt, dt = single_frames(80, tp_scores, fp_scores)
    result = evaluate(gt, dt)
    for metric in ("2d", "bev", "3d"):
        assert ap(result, metric) == pytest.approx(100 * 5 / 12)
        assert ap(result, metric, positions="R11") == pytest.approx(100 * 5 / 11)


def test_hand_built_small_case_follows_devkit_entries():
    """10 cars, TPs at 0.9 0.8 0.7 0.5 0.4 0.2, FPs at 0.85 0.6 0.3.

    With 10 ground truth each TP's recall step (0.1) exceeds 1/40, so
    get_thresholds keeps all six TP scores, one curve entry each (devkit).
    Precision at the thresholds: 1/1, 2/3, 3/4, 4/6, 5/7, 6/9; interpolated:
    1, 3/4, 3/4, 5/7, 5/7, 2/3, then 0.
    R40 = (3/4 + 3/4 + 5/7 + 5/7 + 2/3) / 40; R11 = (1 + 5/7) / 11.
    """
    gt, dt = single_frames(10, [0.9, 0.8, 0.7, 0.5, 0.4, 0.2], [0.85, 0.6, 0.3])
    result = evaluate(gt, dt)
    r40 = (3 / 4 + 3 / 4 + 5 / 7 + 5 / 7 + 2 / 3) / 40
    assert ap(result, "3d") == pytest.approx(100 * r40)
    assert ap(result, "3d", positions="R11") == pytest.approx(100 * (1 + 5 / 7) / 11)
    np.testing.assert_allclose(get_thresholds(np.array([0.5, 0.9, 0.2]), 10), [0.9, 0.5, 0.2])


def test_get_thresholds_subsamples_dense_recall():
    # 80 gt: keeps TP 1 and then TPs 2, 4, ..., 80 (recalls j/40).
    scores = np.linspace(1.0, 0.01, 80)
    kept = get_thresholds(scores, 80)
    assert len(kept) == 41
    np.testing.assert_allclose(kept[1:], scores[1::2])


def _base():
    return single_frames(80, list(np.linspace(0.99, 0.30, 40)), list(np.linspace(0.7, 0.6, 20)))


def _add_to_frame(gt, dt, frame, gt_rows, det_rows):
    gt = list(gt)
    dt = list(dt)
    gt[frame] = ObjectLabels.concatenate([gt[frame], labels(gt_rows)])
    dt[frame] = ObjectLabels.concatenate([dt[frame], labels(det_rows, with_score=True)])
    return gt, dt


@pytest.mark.parametrize(
    "ignored_row",
    [
        {"type": "Van"},
        # Hard-only for easy/moderate: occluded 2 and 30 px high.
        {"occ": 2, "h_px": 30.0},
    ],
)
def test_ignored_ground_truth_changes_nothing(ignored_row):
    base = evaluate(*_base()).to_dict()
    row = dict(ignored_row, x=-8.0, z=30.0, u=600.0)
    det = dict(row, type="Car", score=0.95)
    matched = evaluate(*_add_to_frame(*_base(), 5, [row], [det])).to_dict()
    missed = evaluate(*_add_to_frame(*_base(), 5, [row], [])).to_dict()
    unmatched_fp = evaluate(*_add_to_frame(*_base(), 5, [], [det])).to_dict()
    for key in base:
        if ignored_row.get("type") == "Van" or "/hard" not in key:
            assert matched[key] == pytest.approx(base[key]), key
            assert missed[key] == pytest.approx(base[key]), key
    # The same detection without the ignored gt is a false positive: AP drops.
    assert unmatched_fp["Car_3d/moderate_R40"] < base["Car_3d/moderate_R40"]


def test_other_classes_take_no_part():
    base = evaluate(*_base()).to_dict()
    row = {"type": "Pedestrian", "x": -8.0, "z": 30.0, "u": 600.0}
    extra = evaluate(*_add_to_frame(*_base(), 3, [row], [dict(row, score=0.99)])).to_dict()
    assert extra == pytest.approx(base)


def test_dontcare_swallows_a_false_positive_in_2d_only():
    base = evaluate(*_base()).to_dict()
    fp = {"x": -8.0, "z": 30.0, "u": 600.0, "score": 0.95}
    with_fp = evaluate(*_add_to_frame(*_base(), 5, [], [fp])).to_dict()
    dontcare = {"type": "DontCare", "x": -8.0, "z": 30.0, "u": 590.0, "h_px": 80.0}
    gt, dt = _add_to_frame(*_base(), 5, [dontcare], [fp])
    swallowed = evaluate(gt, dt).to_dict()
    assert with_fp["Car_2d/easy_R40"] < base["Car_2d/easy_R40"]
    assert swallowed["Car_2d/easy_R40"] == pytest.approx(base["Car_2d/easy_R40"])
    # Devkit: in 3D the DontCare's dummy box overlaps nothing, the FP stays.
    assert swallowed["Car_3d/easy_R40"] == pytest.approx(with_fp["Car_3d/easy_R40"])


def test_detections_below_min_height_are_ignored():
    base = evaluate(*_base()).to_dict()
    small_fp = {"x": -8.0, "z": 30.0, "u": 600.0, "h_px": 30.0, "score": 0.95}
    result = evaluate(*_add_to_frame(*_base(), 5, [], [small_fp])).to_dict()
    # 30 px < 40 px: ignored at easy, a false positive at moderate (>= 25 px).
    assert result["Car_3d/easy_R40"] == pytest.approx(base["Car_3d/easy_R40"])
    assert result["Car_3d/moderate_R40"] < base["Car_3d/moderate_R40"]


def test_image_scale_scales_pixel_thresholds():
    gt, dt = _base()
    small_fp = {"x": -8.0, "z": 30.0, "u": 600.0, "h_px": 60.0, "score": 0.95}
    gt, dt = _add_to_frame(gt, dt, 5, [], [small_fp])
    at_kitti = evaluate(gt, dt).to_dict()
    # At twice KITTI's height the 60 px gt and FP are below 80 px: nothing easy is left.
    doubled = evaluate(gt, dt, image_scale=2.0)
    assert doubled.metrics["3d"].num_gt[0] == 0
    assert doubled.to_dict()["Car_3d/easy_R40"] == 0.0
    assert at_kitti["Car_3d/easy_R40"] > 0.0
    # Moderate (25 px -> 50 px) is unchanged.
    assert doubled.to_dict()["Car_3d/moderate_R40"] == pytest.approx(
        at_kitti["Car_3d/moderate_R40"]
    )


def test_one_detection_per_ground_truth():
    # Two detections on the same car: the second is a false positive.
    gt, dt = single_frames(80, [0.9] * 80, [])
    dup = evaluate(*_add_to_frame(gt, dt, 0, [], [{"x": 0.0, "score": 0.95}])).to_dict()
    assert dup["Car_3d/easy_R40"] < 100.0
    assert dup["Car_3d/easy_R40"] == pytest.approx(100 * 80 / 81)


def test_3d_needs_overlap_above_threshold():
    # Shift each detection by 0.5 m along its length (x at ry = 0): BEV/3D IoU
    # (3.4*1.6)/(4.4*1.6) = 0.77 > 0.7 passes; 1.0 m: 2.9/4.9 = 0.59 fails.
    # 2D boxes are identical.
    gt = [labels([{"x": 0.0}]) for _ in range(80)]
    for shift, expect in ((0.5, 100.0), (1.0, 0.0)):
        dt = [labels([{"x": shift, "score": 0.5}], with_score=True)] * 80
        result = evaluate(gt, dt).to_dict()
        assert result["Car_3d/easy_R40"] == pytest.approx(expect)
        assert result["Car_bev/easy_R40"] == pytest.approx(expect)
        assert result["Car_2d/easy_R40"] == pytest.approx(100.0)


def test_config_and_input_errors():
    with pytest.raises(ValueError, match="iou_threshold"):
        EvalConfig(iou_threshold=1.5)
    gt, dt = _base()
    with pytest.raises(ValueError, match="one detection set per frame"):
        evaluate(gt, dt[:-1])
    with pytest.raises(ValueError, match="no score"):
        evaluate(gt[:1], gt[:1])
    with pytest.raises(ValueError, match="image_scale"):
        evaluate(gt, dt, image_scale=0.0)


def test_table_and_keys():
    result = evaluate(*_base())
    keys = result.to_dict()
    for metric in ("2d", "bev", "3d"):
        for d in DIFFICULTIES:
            assert f"Car_{metric}/{d}_R40" in keys and f"Car_{metric}/{d}_R11" in keys
    assert "moderate" in result.table()


def test_folder_matches_arrays(tmp_path):
    kitti_io = pytest.importorskip("detector.io.kitti")
    gt, dt = _base()
    ids = [f"{i:06d}" for i in range(len(gt))]
    pred = tmp_path / "pred"
    pred.mkdir()
    for frame_id, g, d in zip(ids, gt, dt, strict=True):
        path = kitti_io.label_path(tmp_path, frame_id)
        path.parent.mkdir(parents=True, exist_ok=True)
        kitti_io.write_labels(path, g)
        if len(d):
            kitti_io.write_labels(pred / f"{frame_id}.txt", d)
    kitti_io.write_split(tmp_path, "test", ids)
    with pytest.warns(UserWarning, match="no result file"):
        from_folder = evaluate_folder(tmp_path, pred, "test").to_dict()
    assert from_folder == pytest.approx(evaluate(gt, dt).to_dict())


# --- against a looped transliteration of the devkit ---------------------------------


def _reference_ap(gt, dt, metric: str, difficulty: int, thr: float = 0.7) -> tuple[float, float]:
    """Per-object loops as in ``eval.py``'s clean_data / compute_statistics_jit."""
    from detector.boxes.iou import iou_2d, iou_3d, iou_bev

    min_h, max_occ, max_tr = (
        (40, 25, 25)[difficulty],
        (0, 1, 2)[difficulty],
        (0.15, 0.3, 0.5)[difficulty],
    )
    prepared = []
    n_valid = 0
    for g, d in zip(gt, dt, strict=True):
        igt, idet = [], []
        for i in range(len(g)):
            name = g.type[i].lower()
            valid = 1 if name == "car" else 0 if name == "van" else -1
            h = g.bbox[i, 3] - g.bbox[i, 1]
            ignore = g.occluded[i] > max_occ or g.truncated[i] > max_tr or h < min_h
            if valid == 1 and not ignore:
                igt.append(0)
                n_valid += 1
            elif valid == 0 or (ignore and valid == 1):
                igt.append(1)
            else:
                igt.append(-1)
        for j in range(len(d)):
            h = abs(d.bbox[j, 3] - d.bbox[j, 1])
            idet.append(1 if h < min_h else 0 if d.type[j] == "Car" else -1)
        usable_g = np.array([t.lower() in ("car", "van") for t in g.type], dtype=bool)
        ov = np.zeros((len(d), len(g)))
        if len(d) and usable_g.any():
            fn = {"2d": iou_2d, "bev": iou_bev, "3d": iou_3d}[metric]
            a = d.bbox if metric == "2d" else d.boxes
            b = (g.bbox if metric == "2d" else g.boxes)[usable_g]
            ov[:, usable_g] = fn(a, b)
        dc = g.bbox[g.type == "DontCare"]
        prepared.append((ov, np.array(igt), np.array(idet), d.score, dc, d.bbox))

    def stats(ov, igt, idet, score, dc, dbox, compute_fp, thresh):
        assigned = [False] * len(score)
        ign_thr = [compute_fp and s < thresh for s in score]
        tp = fp = fn = 0
        tps = []
        for i in range(len(igt)):
            if igt[i] == -1:
                continue
            det_idx, valid, max_ov, assigned_ign = -1, -1e7, 0.0, False
            for j in range(len(score)):
                if idet[j] == -1 or assigned[j] or ign_thr[j]:
                    continue
                o = ov[j, i]
                if not compute_fp and o > thr and score[j] > valid:
                    det_idx, valid = j, score[j]
                elif compute_fp and o > thr and (o > max_ov or assigned_ign) and idet[j] == 0:
                    max_ov, det_idx, valid, assigned_ign = o, j, 1, False
                elif compute_fp and o > thr and valid == -1e7 and idet[j] == 1:
                    det_idx, valid, assigned_ign = j, 1, True
            if valid == -1e7 and igt[i] == 0:
                fn += 1
            elif valid != -1e7 and (igt[i] == 1 or idet[det_idx] == 1):
                assigned[det_idx] = True
            elif valid != -1e7:
                tp += 1
                tps.append(score[det_idx])
                assigned[det_idx] = True
        if compute_fp:
            for j in range(len(score)):
                if not (assigned[j] or idet[j] in (-1, 1) or ign_thr[j]):
                    fp += 1
            if metric == "2d":
                for c in range(len(dc)):
                    for j in range(len(score)):
                        if assigned[j] or idet[j] in (-1, 1) or ign_thr[j]:
                            continue
                        iw = min(dbox[j, 2], dc[c, 2]) - max(dbox[j, 0], dc[c, 0])
                        ih = min(dbox[j, 3], dc[c, 3]) - max(dbox[j, 1], dc[c, 1])
                        area = (dbox[j, 2] - dbox[j, 0]) * (dbox[j, 3] - dbox[j, 1])
                        if iw > 0 and ih > 0 and iw * ih / area > thr:
                            assigned[j] = True
                            fp -= 1
        return tp, fp, fn, tps

    scores = []
    for p in prepared:
        scores += stats(*p, False, 0.0)[3]
    thresholds = get_thresholds(np.array(scores), n_valid) if scores else np.zeros(0)
    prec = np.zeros(41)
    for t, th in enumerate(thresholds):
        tp = fp = 0
        for p in prepared:
            a, b, _, _ = stats(*p, True, th)
            tp, fp = tp + a, fp + b
        prec[t] = tp / (tp + fp)
    prec = np.array([prec[i:].max() for i in range(41)])
    return prec[1:].sum() / 40 * 100, prec[0::4].sum() / 11 * 100


def _random_frames(rng: np.random.Generator, n_frames: int):
    """Crowded frames: objects near each other, heights near the thresholds, score ties."""
    gt, dt = [], []
    for _ in range(n_frames):
        n = int(rng.integers(0, 6))
        k = int(rng.integers(0, 7))
        base = rng.uniform(-1.0, 1.0, (n + k, 2))
        types = rng.choice(["Car", "Car", "Car", "Van", "Pedestrian"], n)
        g_rows = [
            {
                "type": types[i],
                "x": base[i, 0],
                "z": 20 + base[i, 1],
                "u": 40 * base[i, 0] + 300,
                "h_px": float(rng.choice([20.0, 30.0, 45.0, 60.0])),
                "occ": int(rng.integers(0, 4)),
                "trunc": float(rng.choice([0.0, 0.2, 0.4, 0.6])),
            }
            for i in range(n)
        ]
        if rng.uniform() < 0.3:
            g_rows.append({"type": "DontCare", "u": 600.0, "h_px": 80.0, "x": 0.0})
        src = rng.integers(0, max(n, 1), k)
        d_rows = []
        for j in range(k):
            r = dict(g_rows[src[j]]) if n else {"x": 0.0, "u": 600.0}
            r["type"] = "Car" if rng.uniform() < 0.9 else "Pedestrian"
            r["x"] = r["x"] + rng.normal(0, 0.3)
            r["z"] = r.get("z", 20.0) + rng.normal(0, 0.3)
            r["u"] = r["u"] + rng.normal(0, 8)
            r["h_px"] = float(rng.choice([20.0, 30.0, 45.0, 60.0]))
            r["score"] = float(
                rng.choice([0.3, 0.5, 0.7]) if rng.uniform() < 0.3 else rng.uniform()
            )
            d_rows.append(r)
        gt.append(labels(g_rows))
        dt.append(labels(d_rows, with_score=True))
    return gt, dt


def test_vectorised_matches_looped_devkit():
    gt, dt = _random_frames(np.random.default_rng(7), 120)
    result = evaluate(gt, dt)
    checked = 0
    for metric in ("2d", "bev", "3d"):
        for d, name in enumerate(DIFFICULTIES):
            r40, r11 = _reference_ap(gt, dt, metric, d)
            assert ap(result, metric, name) == pytest.approx(r40, abs=1e-9), (metric, name)
            assert ap(result, metric, name, "R11") == pytest.approx(r11, abs=1e-9)
            checked += r40 > 0
    assert checked >= 6  # the case is not trivially all-zero


def test_second_pass_takes_greatest_overlap():
    """2D boxes 80 px wide. Frame 0: gt1 at u=0, gt2 at u=10; det B (index 0,
    score 0.8) at u=-8 overlaps gt1 by 72/88 and gt2 by 62/98 < 0.7; det A
    (score 0.9) at u=3 overlaps gt1 by 77/83 and gt2 by 73/87. Frame 1: one TP
    at score 0.1. First pass: gt1 takes A (highest score), gt2 none -> TP
    scores 0.9, 0.1, both thresholds kept (3 gt). Second pass at 0.1: gt1
    takes A (greatest overlap, not B the first), gt2 is missed, B is an FP:
    precision 1 at 0.9 and 2/3 at 0.1. R40 = (2/3) / 40, R11 = 1 / 11.
    """
    gt = [labels([{"u": 0.0}, {"u": 10.0}]), labels([{"u": 0.0}])]
    dt = [
        labels([{"u": -8.0, "score": 0.8}, {"u": 3.0, "score": 0.9}], with_score=True),
        labels([{"u": 0.0, "score": 0.1}], with_score=True),
    ]
    result = evaluate(gt, dt)
    assert ap(result, "2d") == pytest.approx(100 * (2 / 3) / 40)
    assert ap(result, "2d", positions="R11") == pytest.approx(100 / 11)
