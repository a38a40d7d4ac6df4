"""Recall of the detector's two proposal sources by distance, on a sandbox split.

Without LiDAR (a dropout that takes the whole sweep) the RGB proposal net is
the only source of boxes, so its recall at range bounds what the detector can
report, and no uncertainty bound can widen for a car that is never proposed.

A ground-truth car counts (its 2D box at least ``--min-height`` px tall, KITTI
occlusion 0 or 1) when a proposal overlaps its 2D box at IoU >= ``--iou``;
distance is the camera-frame depth z of its centre (m).

    python studies/proposal_recall.py --data data/test_clear [--checkpoint CKPT] \
        [--lane-split 2] [--proposal-box-nms-iou IOU|peaks] [--json OUT]

``--lane-split X`` splits each source's row into the cars in the ego's lane
(camera |x| < X m) and the others; ``--proposal-box-nms-iou`` sets how the RGB
heatmap becomes boxes (``DetectorConfig.proposal_box_nms_iou``; ``peaks``:
CenterNet's 3 x 3 maxima).
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np

from detector.boxes.iou import iou_2d
from detector.boxes.nms import PROPOSAL_BOX_NMS_IOU
from detector.detect import DetectorConfig, MCFFDetector
from detector.io.kitti import KittiDataset
from mcff.arguments import box_nms_iou

BINS_M = (0.0, 15.0, 30.0, 45.0, np.inf)
"""Depth bins of the table (m)."""


def recall_by_distance(
    detector: MCFFDetector,
    data: Path,
    split: str,
    iou: float,
    min_height_px: float,
    lane_split_m: float | None = None,
) -> dict[str, dict[str, list[int]]]:
    """``{source: {bin label: [found, cars]}}`` for sources ``rgb``, ``lidar``, ``either``;
    with ``lane_split_m`` each source twice, ``"<source>, ego lane"`` (camera
    ``|x| < lane_split_m``) and ``"<source>, other lanes"``."""
    labels = [
        f"{lo:g}-{hi:g}" if np.isfinite(hi) else f">={lo:g}"
        for lo, hi in itertools.pairwise(BINS_M)
    ]
    groups = [""] if lane_split_m is None else [", ego lane", ", other lanes"]
    counts = {
        s + g: {b: [0, 0] for b in labels} for s in ("rgb", "lidar", "either") for g in groups
    }
    for frame in KittiDataset(data).frames(split):
        if frame.labels is None:
            raise ValueError(f"frame {frame.frame_id} has no labels")
        cars = frame.labels.select(frame.labels.type == "Car")
        keep = (cars.bbox[:, 3] - cars.bbox[:, 1] >= min_height_px) & (cars.occluded <= 1)
        boxes = cars.bbox[keep]
        bins = np.searchsorted(BINS_M, cars.location[keep, 2], side="right") - 1
        if lane_split_m is None:
            group = [""] * len(boxes)
        else:
            ego = np.abs(cars.location[keep, 0]) < lane_split_m
            group = [groups[0] if e else groups[1] for e in ego]
        found = {
            name: _found(boxes, proposals.boxes, iou)
            for name, proposals in (
                ("rgb", detector.rgb_proposals(frame)),
                ("lidar", detector.lidar_proposals(frame)),
            )
        }
        found["either"] = found["rgb"] | found["lidar"]
        for source, hit in found.items():
            for b, h, g in zip(bins, hit, group, strict=True):
                counts[source + g][labels[b]][0] += int(h)
                counts[source + g][labels[b]][1] += 1
    return counts


def _found(cars: np.ndarray, proposals: np.ndarray, iou: float) -> np.ndarray:
    """(N,) whether each of (N, 4) car boxes has a (M, 4) proposal at 2D IoU >= ``iou``."""
    if len(cars) == 0 or len(proposals) == 0:
        return np.zeros(len(cars), dtype=bool)
    return iou_2d(cars, proposals).max(axis=1) >= iou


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
    parser.add_argument(
        "--lane-split", type=float, default=None, help="ego lane's half-width, m (rows per lane)"
    )
    parser.add_argument(
        "--proposal-box-nms-iou",
        type=box_nms_iou,
        default=PROPOSAL_BOX_NMS_IOU,
        help="IoU of the RGB proposals' box NMS, or 'peaks'",
    )
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if not 0.0 < args.iou <= 1.0:
        parser.error(f"--iou must lie in (0, 1], got {args.iou}")
    if not (args.data / "ImageSets" / f"{args.split}.txt").is_file():
        parser.error(f"--data {args.data}: no split list ImageSets/{args.split}.txt")
    # Proposals need no calibrator: an uncalibrated training checkpoint works too.
    config = DetectorConfig(calibration="none", proposal_box_nms_iou=args.proposal_box_nms_iou)
    detector = MCFFDetector.from_checkpoint(args.checkpoint, config)
    counts = recall_by_distance(
        detector, args.data, args.split, args.iou, args.min_height, args.lane_split
    )
    print(table(counts))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        payload = {"data": str(args.data), "split": args.split, "checkpoint": args.checkpoint}
        args.json.write_text(
            json.dumps({**payload, "iou": args.iou, "recall": counts}, indent=1) + "\n"
        )


if __name__ == "__main__":
    main()
