"""Where detectors' boxes miss on one sandbox split: the errors of the cars found, and oracle AP.

Detections are matched to the ground-truth cars by bird's-eye centre
distance (greedy by score, up to ``--max-distance`` m), so a box too far off
for IoU 0.7 still counts as found; the first table gives the matches' mean
errors, the second the same by the car's depth, the third the moderate AP3D
(R40) with one error component of every matched detection replaced by its
car's (``box_errors``). Where a folder holds the bounds files of
its result rows, a fourth table splits its MAU between the detections near a
car and the rest: MAU averages over every detection, so a few wide boxes
near no car can move it while the bounds on the cars stay the same.

    python studies/detector_errors.py --data data/test_clear --pred PRED [--pred PRED ...] \\
        [--labels A,B,...] [--split test] [--max-distance 2.0] [--iou 0.7] [--ranges 15,30,45] \\
        [--json OUT]

``PRED`` are folders of ``mcff detector predict`` result files (and their
``.npz`` bounds, for the fourth table).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from box_errors import (
    DEFAULT_MAX_DISTANCE_M,
    FIXES,
    MatchedBoxes,
    fix_matched,
    match_boxes,
)
from detector_tables import table  # studies/, beside this script

from detector.io import kitti as kitti_io
from detector.metrics.kitti_eval import EvalConfig, LoadedSplit, evaluate, load_split
from detector.metrics.uncertainty import box_uncertainty

AP_KEY = "Car_3d/moderate_R40"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="KITTI-layout sandbox folder")
    parser.add_argument(
        "--split", default="test", help="split list of DATA/ImageSets (default test)"
    )
    parser.add_argument(
        "--pred", type=Path, action="append", required=True, help="prediction folder (repeatable)"
    )
    parser.add_argument("--labels", help="names of the folders, comma-separated")
    parser.add_argument(
        "--max-distance",
        type=float,
        default=DEFAULT_MAX_DISTANCE_M,
        help=f"bird's-eye centre distance of a match, m (default {DEFAULT_MAX_DISTANCE_M})",
    )
    parser.add_argument("--iou", type=float, default=0.7, help="3D IoU of AP (default 0.7)")
    parser.add_argument(
        "--ranges",
        default="15,30,45",
        help="depth edges (m) of the by-range table, comma-separated (default 15,30,45)",
    )
    parser.add_argument("--json", type=Path, help="write the figures as JSON")
    return parser.parse_args(argv)


def labels_of(args: argparse.Namespace) -> list[str]:
    return args.labels.split(",") if args.labels else [p.name for p in args.pred]


def check(args: argparse.Namespace) -> list[str]:
    """The problems with the arguments, before anything is read."""
    problems = []
    if len(labels_of(args)) != len(args.pred):
        problems.append(
            f"--labels: give one name per --pred ({len(args.pred)}), got {args.labels!r}"
        )
    if not (args.data / "ImageSets" / f"{args.split}.txt").is_file():
        problems.append(f"--data {args.data}: no split list ImageSets/{args.split}.txt")
    problems += [f"--pred {p}: no such folder" for p in args.pred if not p.is_dir()]
    if not (math.isfinite(args.max_distance) and args.max_distance > 0.0):
        problems.append(f"--max-distance must be a positive distance in m, got {args.max_distance}")
    if not 0.0 < args.iou < 1.0:
        problems.append(f"--iou must lie in (0, 1), got {args.iou}")
    try:
        edges = range_edges(args.ranges)
    except ValueError:
        edges = []
    increasing = all(b > a for a, b in zip([0.0, *edges], edges, strict=False))
    if not edges or not all(map(math.isfinite, edges)) or not increasing:
        problems.append(f"--ranges must be increasing positive depths in m, got {args.ranges!r}")
    return problems


def range_edges(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def range_bins(edges: list[float]) -> list[tuple[float, float]]:
    """Depth bins [0, e1), [e1, e2), ..., [en, inf) in metres."""
    bounds = [0.0, *edges, math.inf]
    return list(zip(bounds[:-1], bounds[1:], strict=True))


def analyse(
    data: Path,
    pred: Path,
    split: str,
    config: EvalConfig,
    max_distance_m: float,
    bins: list[tuple[float, float]],
) -> dict:
    """One folder's error summary, overall and by the cars' depth, and its AP with each fix."""
    loaded = load_split(data, pred, split)
    if loaded.missing_predictions:
        print(
            f"detector_errors: warning: {len(loaded.missing_predictions)} of "
            f"{len(loaded.frame_ids)} frames have no result file in {pred}; counted as no "
            "detections",
            file=sys.stderr,
        )
    matched = match_boxes(loaded.gt, loaded.dt, config=config, max_distance_m=max_distance_m)
    gt_depth = np.concatenate(
        [g.location[g.of_class(config.current_class), 2] for g in loaded.gt] or [np.zeros(0)]
    )
    by_range = {}
    for low, high in bins:
        near = (matched.gt_boxes[:, 5] >= low) & (matched.gt_boxes[:, 5] < high)
        cars = int(((gt_depth >= low) & (gt_depth < high)).sum())
        in_range = replace(matched.select(near), num_gt=cars)
        by_range[f"{low:g}-{high:g}"] = in_range.summary(config.iou_threshold)

    def ap(dt: list) -> dict[str, float]:
        return evaluate(loaded.gt, dt, image_scale=loaded.image_scale, config=config).to_dict()

    oracle = {"as predicted": ap(loaded.dt)}
    oracle.update({fix: ap(fix_matched(loaded.dt, matched, fix)) for fix in FIXES})
    return {
        "errors": matched.summary(config.iou_threshold),
        "by_range": by_range,
        "ap": oracle,
        "bounds": bounds_summary(loaded, matched, pred, config.current_class, bins[-1][0]),
    }


def bounds_summary(
    loaded: LoadedSplit, matched: MatchedBoxes, pred: Path, cls: str, far_m: float
) -> dict[str, float] | None:
    """MAU over the class's detections, split into those matched to a car and the rest.

    ``u`` is a box's mean interval width over its 24 coordinates (m, docs/design.md §5).
    ``rest_beyond`` is the share of the rest deeper than ``far_m`` (camera z,
    m). None when a frame's result rows have no bounds file beside them.
    """
    with_rows = [f for f, dt in zip(loaded.frame_ids, loaded.dt, strict=True) if len(dt)]
    if not all((pred / f"{frame_id}.npz").is_file() for frame_id in with_rows):
        return None
    lower, upper = kitti_io.read_split_bounds(pred, loaded.frame_ids, loaded.dt)
    u, near, depth, score = [], [], [], []
    for i, dt in enumerate(loaded.dt):
        rows = np.flatnonzero(dt.of_class(cls))
        u.append(box_uncertainty(lower[i][rows], upper[i][rows]))
        matched_here = np.zeros(len(dt), dtype=bool)
        matched_here[matched.det_index[matched.frame == i]] = True
        near.append(matched_here[rows])
        depth.append(dt.location[rows, 2])
        score.append(dt.score[rows] if dt.score is not None else np.zeros(len(rows)))
    u_all, near_all = np.concatenate(u), np.concatenate(near)
    rest = ~near_all
    rest_score = np.concatenate(score)[rest]

    def mean(values: np.ndarray) -> float:
        return float(values.mean()) if len(values) else float("nan")

    return {
        "num_detections": float(len(u_all)),
        "mau": mean(u_all),
        "num_near": float(near_all.sum()),
        "u_near": mean(u_all[near_all]),
        "num_rest": float(rest.sum()),
        "u_rest": mean(u_all[rest]),
        "rest_beyond": mean(np.concatenate(depth)[rest] > far_m),
        "far_m": far_m,
        "rest_score_median": float(np.median(rest_score)) if len(rest_score) else float("nan"),
    }


def errors_table(names: list[str], results: list[dict], iou: float) -> str:
    header = [
        "predictions",
        "cars found (of)",
        f"IoU >= {iou}",
        "centre (m)",
        "abs error x / y / z (m)",
        "z bias (m)",
        "abs error h / w / l (m)",
        "a constant size's h / w / l (m)",
        "size corr h / w / l",
        "heading (deg)",
        "flipped",
    ]
    rows = []
    for name, result in zip(names, results, strict=True):
        e = result["errors"]
        rows.append(
            [
                name,
                f"{e['recall']:.3f} ({e['num_gt']:.0f})",
                f"{e['above_iou']:.3f}",
                f"{e['centre_distance']:.3f}",
                " / ".join(f"{e[f'location_{a}_abs']:.3f}" for a in "xyz"),
                f"{e['location_z_bias']:+.3f}",
                " / ".join(f"{e[f'dimension_{d}_abs']:.3f}" for d in "hwl"),
                " / ".join(f"{e[f'dimension_{d}_abs_at_mean']:.3f}" for d in "hwl"),
                " / ".join(f"{e[f'dimension_{d}_corr']:+.2f}" for d in "hwl"),
                f"{e['rotation_error_deg']:.2f}",
                f"{e['flipped']:.3f}",
            ]
        )
    return table(header, rows)


def range_table(names: list[str], results: list[dict], iou: float) -> str:
    header = [
        "predictions",
        "depth (m)",
        "cars found (of)",
        f"IoU >= {iou}",
        "abs error x / z (m)",
        "z bias (m)",
        "abs error l (m)",
        "a constant length's (m)",
        "size corr l",
    ]
    rows = []
    for name, result in zip(names, results, strict=True):
        for depth, e in result["by_range"].items():
            rows.append(
                [
                    name,
                    depth,
                    f"{e['recall']:.3f} ({e['num_gt']:.0f})",
                    f"{e['above_iou']:.3f}",
                    f"{e['location_x_abs']:.3f} / {e['location_z_abs']:.3f}",
                    f"{e['location_z_bias']:+.3f}",
                    f"{e['dimension_l_abs']:.3f}",
                    f"{e['dimension_l_abs_at_mean']:.3f}",
                    f"{e['dimension_l_corr']:+.2f}",
                ]
            )
    return table(header, rows)


def oracle_table(names: list[str], results: list[dict]) -> str:
    fixes = ["as predicted", *FIXES]
    header = ["predictions", *[f if f == "as predicted" else f"{f} fixed" for f in fixes]]
    rows = [
        [name, *(f"{result['ap'][f][AP_KEY]:.2f}" for f in fixes)]
        for name, result in zip(names, results, strict=True)
    ]
    return table(header, rows)


def bounds_table(names: list[str], results: list[dict]) -> str:
    header = [
        "predictions",
        "detections",
        "MAU (m)",
        "near a car: n / u (m)",
        "the rest: n / u (m)",
        "the rest beyond (m): share",
        "the rest's median score",
    ]
    rows = []
    for name, result in zip(names, results, strict=True):
        b = result["bounds"]
        if b is None:
            rows.append([name, "no bounds files", "", "", "", "", ""])
            continue
        rows.append(
            [
                name,
                f"{b['num_detections']:.0f}",
                f"{b['mau']:.3f}",
                f"{b['num_near']:.0f} / {b['u_near']:.3f}",
                f"{b['num_rest']:.0f} / {b['u_rest']:.3f}",
                f"{b['far_m']:g}: {b['rest_beyond']:.2f}",
                f"{b['rest_score_median']:.2f}",
            ]
        )
    return table(header, rows)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    problems = check(args)
    if problems:
        print("\n".join(f"detector_errors: error: {p}" for p in problems), file=sys.stderr)
        return 2
    config = EvalConfig(iou_threshold=args.iou)
    bins = range_bins(range_edges(args.ranges))
    try:
        results = [
            analyse(args.data, pred, args.split, config, args.max_distance, bins)
            for pred in args.pred
        ]
    except (OSError, ValueError) as exc:
        print(f"detector_errors: error: {exc}", file=sys.stderr)
        return 2
    names = labels_of(args)
    print(f"{args.data}, split {args.split}, matched within {args.max_distance} m")
    print(errors_table(names, results, args.iou))
    print("\nBy the depth of the car (camera z)")
    print(range_table(names, results, args.iou))
    print(f"\nModerate AP3D R40 at IoU {args.iou}, with one error of the cars found fixed")
    print(oracle_table(names, results))
    print(
        f"\nBounds: u is a box's mean interval width (m); near a car: matched within "
        f"{args.max_distance} m"
    )
    print(bounds_table(names, results))
    if args.json is not None:

        def finite(figures: dict[str, float]) -> dict[str, float | None]:
            return {k: (v if math.isfinite(v) else None) for k, v in figures.items()}

        payload = {
            "data": str(args.data),
            "split": args.split,
            "max_distance_m": args.max_distance,
            "iou_threshold": args.iou,
            "runs": {
                name: {
                    "pred": str(pred),
                    "errors": finite(result["errors"]),
                    "by_range": {d: finite(e) for d, e in result["by_range"].items()},
                    "ap": {fix: finite(ap) for fix, ap in result["ap"].items()},
                    "bounds": None if result["bounds"] is None else finite(result["bounds"]),
                }
                for name, pred, result in zip(names, args.pred, results, strict=True)
            },
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(payload, indent=1, sort_keys=True) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
