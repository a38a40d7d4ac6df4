"""Recall of the detector's two proposal sources by distance, on a sandbox split.

Without LiDAR (a dropout that takes the whole sweep) the RGB proposal net is
the only source of boxes, so its recall at range bounds what the detector can
report, and no uncertainty bound can widen for a car that is never proposed.

A ground-truth car counts (its 2D box at least ``--min-height`` px tall, KITTI
occlusion 0 or 1) when a proposal overlaps its 2D box at IoU >= ``--iou``;
distance is the camera-frame depth z of its centre (m).

    python bench/proposal_recall.py --data /work/data/test_clear [--checkpoint CKPT] [--json OUT]
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np

from detector.detect import DetectorConfig, MCFFDetector
from detector.kitti_io import KittiDataset

BINS_M = (0.0, 15.0, 30.0, 45.0, np.inf)
"""Depth bins of the table (m)."""


def iou_one_to_many(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(4,) and (N, 4) pixel boxes ``x1, y1, x2, y2`` -> (N,) 2D IoU."""
    x1 = np.maximum(box[0], boxes[:, 0])
    y1 = np.maximum(box[1], boxes[:, 1])
    x2 = np.minimum(box[2], boxes[:, 2])
    y2 = np.minimum(box[3], boxes[:, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    return inter / np.maximum(area + areas - inter, 1e-9)


def recall_by_distance(
    detector: MCFFDetector, data: Path, split: str, iou: float, min_height_px: float
) -> dict[str, dict[str, list[int]]]:
    """``{source: {bin label: [found, cars]}}`` for sources ``rgb``, ``lidar``, ``either``."""
    labels = [
        f"{lo:g}-{hi:g}" if np.isfinite(hi) else f">={lo:g}"
        for lo, hi in itertools.pairwise(BINS_M)
    ]
    counts = {s: {b: [0, 0] for b in labels} for s in ("rgb", "lidar", "either")}
    cfg = detector.config
    for frame in KittiDataset(data).frames(split):
        if frame.labels is None:
            raise ValueError(f"frame {frame.frame_id} has no labels")
        cars = frame.labels.select(frame.labels.type == "Car")
        rgb = detector.proposal_net.propose(
            frame.image, cfg.proposal_score_threshold, cfg.max_proposals
        )[0].boxes
        lidar = detector.lidar_proposals(frame).boxes
        for box, depth, occluded in zip(cars.bbox, cars.location[:, 2], cars.occluded, strict=True):
            if box[3] - box[1] < min_height_px or occluded > 1:
                continue
            label = labels[int(np.searchsorted(BINS_M, depth, side="right")) - 1]
            hit_rgb = len(rgb) > 0 and iou_one_to_many(box, rgb).max() >= iou
            hit_lidar = len(lidar) > 0 and iou_one_to_many(box, lidar).max() >= iou
            for source, hit in (
                ("rgb", hit_rgb),
                ("lidar", hit_lidar),
                ("either", hit_rgb or hit_lidar),
            ):
                counts[source][label][0] += int(hit)
                counts[source][label][1] += 1
    return counts


def table(counts: dict[str, dict[str, list[int]]]) -> str:
    bins = list(next(iter(counts.values())))
    lines = [
        "| source | " + " | ".join(f"{b} m" for b in bins) + " |",
        "|" + "---|" * (1 + len(bins)),
    ]
    for source, per_bin in counts.items():
        cells = [f"{h / n:.2f} ({h}/{n})" if n else "-" for h, n in per_bin.values()]
        lines.append(f"| {source} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, required=True, help="KITTI-layout sandbox folder")
    parser.add_argument("--split", default="test")
    parser.add_argument("--checkpoint", default="default", help="CKPT or default (the shipped one)")
    parser.add_argument("--iou", type=float, default=0.5, help="2D IoU a proposal needs")
    parser.add_argument("--min-height", type=float, default=5.0, help="smallest car box, px")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if not 0.0 < args.iou <= 1.0:
        parser.error(f"--iou must lie in (0, 1], got {args.iou}")
    if not (args.data / "ImageSets" / f"{args.split}.txt").is_file():
        parser.error(f"--data {args.data}: no split list ImageSets/{args.split}.txt")
    # Proposals need no calibrator: an uncalibrated training checkpoint works too.
    detector = MCFFDetector.from_checkpoint(args.checkpoint, DetectorConfig(calibration="none"))
    counts = recall_by_distance(detector, args.data, args.split, args.iou, args.min_height)
    print(table(counts))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        payload = {"data": str(args.data), "split": args.split, "checkpoint": args.checkpoint}
        args.json.write_text(
            json.dumps({**payload, "iou": args.iou, "recall": counts}, indent=1) + "\n"
        )


if __name__ == "__main__":
    main()
