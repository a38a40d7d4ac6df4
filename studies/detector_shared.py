"""Two detectors' bounds on the ground-truth cars both matched, on one sandbox split.

MAU over all detections and coverage over each model's own matches compare
models that found different cars: a model that matches only the easy ones
looks narrower. Here both are measured on the same cars (3D IoU >= ``--iou``
for each, greedy by score as in ``mcff detector eval``), with a bootstrap over
frames for the difference of their MAUs (``detector.metrics.uncertainty``).

    python studies/detector_shared.py --data data/test_clear --pred PRED_A --pred PRED_B \\
        [--labels A,B] [--split test] [--iou 0.7] [--resamples 2000] [--seed 0] [--json OUT]

``PRED_*`` are folders of ``mcff detector predict`` (result files and their
``.npz`` bounds).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
from detector_tables import table  # studies/, beside this script

from detector.io import kitti as kitti_io
from detector.metrics.kitti_eval import EvalConfig, load_split
from detector.metrics.uncertainty import (
    MatchedObjects,
    SharedComparison,
    compare_on_shared_objects,
    matched_objects,
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="KITTI-layout sandbox folder")
    parser.add_argument(
        "--split", default="test", help="split list of DATA/ImageSets (default test)"
    )
    parser.add_argument(
        "--pred", type=Path, action="append", required=True, help="prediction folder (give two)"
    )
    parser.add_argument("--labels", default="A,B", help="names of the two, comma-separated")
    parser.add_argument("--iou", type=float, default=0.7, help="3D IoU of a match (default 0.7)")
    parser.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap")
    parser.add_argument("--json", type=Path, help="write the figures as JSON")
    return parser.parse_args(argv)


def check(args: argparse.Namespace) -> list[str]:
    """The problems with the arguments, before anything is read."""
    problems = []
    if len(args.pred) != 2:
        problems.append(f"--pred: give exactly two folders, got {len(args.pred)}")
    if len(args.labels.split(",")) != 2:
        problems.append(f"--labels: give two names, got {args.labels!r}")
    if not (args.data / "ImageSets" / f"{args.split}.txt").is_file():
        problems.append(f"--data {args.data}: no split list ImageSets/{args.split}.txt")
    problems += [f"--pred {p}: no such folder" for p in args.pred if not p.is_dir()]
    if not 0.0 < args.iou <= 1.0:
        problems.append(f"--iou must lie in (0, 1], got {args.iou}")
    if args.resamples < 1:
        problems.append(f"--resamples must be >= 1, got {args.resamples}")
    return problems


def matched(data: Path, pred: Path, split: str, config: EvalConfig) -> MatchedObjects:
    """The cars one prediction folder matched, with its bounds on them."""
    loaded = load_split(data, pred, split)
    lower, upper = kitti_io.read_split_bounds(pred, loaded.frame_ids, loaded.dt)
    return matched_objects(loaded.gt, loaded.dt, lower, upper, config=config)


def comparison_table(labels: list[str], counts: list[int], result: SharedComparison) -> str:
    """The comparison as a one-row markdown table."""
    a, b = labels
    header = [
        "A / B",
        "matched A / B",
        "shared (frames)",
        "MAU A / B (m)",
        f"A - B [{result.confidence:.0%} CI] (m)",
        "A narrower",
        "coverage per coordinate A / B",
        "box-wise A / B",
    ]
    row = [
        f"{a} / {b}",
        f"{counts[0]} / {counts[1]}",
        f"{result.num_objects} ({result.num_frames})",
        f"{result.mau_a:.3f} / {result.mau_b:.3f}",
        f"{result.difference:+.3f} [{result.difference_low:+.3f}, {result.difference_high:+.3f}]",
        f"{result.fraction_a_narrower:.2f}",
        f"{result.coverage_coordinate_a:.3f} / {result.coverage_coordinate_b:.3f}",
        f"{result.coverage_box_a:.3f} / {result.coverage_box_b:.3f}",
    ]
    return table(header, [row])


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    problems = check(args)
    if problems:
        print("\n".join(f"detector_shared: error: {p}" for p in problems), file=sys.stderr)
        return 2
    config = EvalConfig(iou_threshold=args.iou)
    try:
        a, b = (matched(args.data, pred, args.split, config) for pred in args.pred)
    except (OSError, ValueError) as exc:
        print(f"detector_shared: error: {exc}", file=sys.stderr)
        return 2
    result = compare_on_shared_objects(
        a, b, np.random.default_rng(args.seed), resamples=args.resamples
    )
    labels = args.labels.split(",")
    print(f"{args.data}, split {args.split}, match at 3D IoU {args.iou}")
    print(comparison_table(labels, [len(a), len(b)], result))
    if args.json is not None:
        figures = {k: (v if math.isfinite(v) else None) for k, v in result.to_dict().items()}
        payload = {
            **figures,
            "labels": labels,
            "pred": [str(p) for p in args.pred],
            "data": str(args.data),
            "split": args.split,
            "iou_threshold": args.iou,
            "seed": args.seed,
            "num_matched_a": len(a),
            "num_matched_b": len(b),
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(payload, indent=1, sort_keys=True) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
