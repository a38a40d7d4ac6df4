"""Why does the detector miss the visible cars it misses? One cause per car, by depth.

    python studies/miss_causes.py --data data/val_fog_4210 [--split test] [--checkpoint default] \\
        [--weather fog,lidar_dropout] [--json OUT]

Every visible (KITTI moderate, pixel thresholds times the frame's image
scale) car of the split is put in the first of these that applies:

- ``found``: a reported detection (the checkpoint's defaults: its bounds and,
  where it has one, the clear range's fitted score threshold) is matched to it
  by the honest rule (greedy by score, bird's-eye centre distance < 2 m);
- ``no proposal``: neither the RGB nor the LiDAR proposals overlap its 2D box
  at IoU >= 0.5;
- ``box off``: proposals overlap it, but no box the network makes from any of
  the frame's proposals has its centre within 2 m of the car's;
- ``below threshold``: such a box exists but scores under the reporting threshold;
- ``other``: a near box scores above it and still is not matched (NMS or the
  greedy match gave it to another car).

Depth bins are the camera-frame z of the car (m). Prints a Markdown table per
weather present in the split.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from detector.boxes.iou import iou_2d
from detector.boxes.matching import bev_centre_distance, match_by_centre
from detector.conformal.clear_range import visible_cars
from detector.detect import MCFFDetector
from detector.frames import Frame
from detector.io.kitti import KittiDataset
from detector.proposals.proposal_set import merge_proposals

CAUSES = ("found", "no proposal", "box off", "below threshold", "other")
DEPTH_BINS_M = (0.0, 20.0, 45.0, np.inf)
MATCH_M = 2.0
PROPOSAL_IOU = 0.5


def depth_label(z: float) -> str:
    """The ``DEPTH_BINS_M`` bin of a depth, e.g. ``"20-45"`` or ``">=45"``."""
    for lo, hi in zip(DEPTH_BINS_M[:-1], DEPTH_BINS_M[1:], strict=True):
        if lo <= z < hi:
            return f"{lo:g}-{hi:g}" if np.isfinite(hi) else f">={lo:g}"
    raise ValueError(f"depth {z} outside the bins {DEPTH_BINS_M}")


def frame_causes(detector: MCFFDetector, frame: Frame, threshold: float) -> list[tuple[str, float]]:
    """(cause, depth m) of each visible car of ``frame``, in label order."""
    assert frame.labels is not None
    cars = frame.labels.select(frame.labels.type == "Car")
    if not len(cars):
        return []
    visible = visible_cars(cars, frame.meta.image_scale if frame.meta is not None else 1.0)
    reported = detector.detect(frame)
    rows = match_by_centre(reported.boxes, reported.score, cars.boxes, MATCH_M)
    found = np.zeros(len(cars), dtype=bool)
    found[rows[rows >= 0]] = True
    rgb, lidar = detector.rgb_proposals(frame), detector.lidar_proposals(frame)
    proposals = merge_proposals(rgb, lidar, detector.config.merge_iou)
    raw = detector.raw(frame, proposals) if len(proposals) else None
    weight = detector.config.proposal_score_weight
    out = []
    for i in np.flatnonzero(visible):
        box = cars.bbox[i : i + 1]
        overlap = max(float(iou_2d(box, p.boxes).max()) if len(p) else 0.0 for p in (rgb, lidar))
        if found[i]:
            cause = "found"
        elif overlap < PROPOSAL_IOU or raw is None:
            cause = "no proposal"
        else:
            near = bev_centre_distance(raw.boxes, cars.boxes[i : i + 1])[:, 0] < MATCH_M
            score = raw.network_score ** (1.0 - weight) * proposals.scores**weight
            if not near.any():
                cause = "box off"
            elif score[near].max() < threshold:
                cause = "below threshold"
            else:
                cause = "other"
        out.append((cause, float(cars.location[i, 2])))
    return out


def count_causes(
    detector: MCFFDetector, data: Path, split: str, weathers: set[str] | None
) -> dict[str, dict[str, Counter[str]]]:
    """``{weather: {depth bin or "all": Counter(cause)}}`` over the split's frames."""
    entry = detector.active_clear_range()
    threshold = detector.config.score_threshold
    if entry is not None:
        threshold = max(threshold, entry.fitted_threshold)
    table: dict[str, dict[str, Counter[str]]] = defaultdict(lambda: defaultdict(Counter))
    for frame in KittiDataset(data).frames(split):
        weather = frame.meta.weather if frame.meta is not None else "?"
        if weathers is not None and weather not in weathers:
            continue
        for cause, z in frame_causes(detector, frame, threshold):
            table[weather]["all"][cause] += 1
            table[weather][depth_label(z)][cause] += 1
    return table


def markdown(table: dict[str, dict[str, Counter[str]]]) -> str:
    lines = ["| weather | depth (m) | cars | " + " | ".join(CAUSES) + " |"]
    lines.append("|" + "---|" * (3 + len(CAUSES)))
    for weather in sorted(table):
        for depth in sorted(table[weather], key=lambda d: (d != "all", d)):
            counts = table[weather][depth]
            n = sum(counts.values())
            cells = [f"{counts[c]} ({counts[c] / n:.2f})" for c in CAUSES]
            lines.append(f"| {weather} | {depth} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, required=True, help="KITTI-layout sandbox folder")
    parser.add_argument("--split", default="test")
    parser.add_argument("--checkpoint", default="default", help="CKPT or default")
    parser.add_argument("--weather", default=None, help="comma-separated presets (default: all)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if not (args.data / "ImageSets" / f"{args.split}.txt").is_file():
        parser.error(f"--data {args.data}: no split list ImageSets/{args.split}.txt")
    weathers = set(args.weather.split(",")) if args.weather else None
    detector = MCFFDetector.from_checkpoint(args.checkpoint)
    table = count_causes(detector, args.data, args.split, weathers)
    print(markdown(table))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        plain = {w: {d: dict(c) for d, c in per.items()} for w, per in table.items()}
        payload = {"data": str(args.data), "split": args.split, "checkpoint": args.checkpoint}
        args.json.write_text(json.dumps({**payload, "causes": plain}, indent=1) + "\n")


if __name__ == "__main__":
    main()
