"""Would a geometric depth cue place the camera-only boxes better than the network does?

    python studies/depth_cues.py --data data/val_fog_4210 --data data/val_lidar_dropout_4211 \\
        [--split test] [--checkpoint default] [--json OUT]

Under fog and LiDAR dropout the far cars' frustums hold few points, so their
depth comes from the camera branch, and a share of those boxes lands 2 m or
more off. Monocular 3D detectors use two closed-form cues from the 2D box;
each is computed here for every visible (KITTI moderate) car that a merged
proposal overlaps at 2D IoU >= 0.5, beside the network's own box for that
proposal:

- ground plane: a flat road seen from a camera ``h`` metres above it puts
  the bottom edge of the box at depth ``fy * h / (bottom - cy)`` (the near
  face of the car, so an offset to the box centre is fitted per group);
- height: a car of height ``H`` (the sandbox's mean) ``h_px`` pixels tall
  is at ``fy * H / h_px``.

The camera height is the median bottom-face ``y`` of the split's labels
(the rig is fixed). Each cue is also computed from the car's true 2D box,
the best any 2D stage could give it. Per weather, depth bin and frustum
point count: the median absolute depth error (m) and the share off by more
than 2 m (the honest matching radius).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from detector.boxes.iou import iou_2d
from detector.conformal.clear_range import visible_cars
from detector.detect import MCFFDetector
from detector.io.kitti import KittiDataset
from detector.proposals.proposal_set import merge_proposals

DEPTH_BINS_M = ((0.0, 20.0), (20.0, 45.0), (45.0, np.inf))
FEW_POINTS = 5
"""Frustums with fewer points than this are "camera-only"."""
MEAN_CAR_HEIGHT_M = 1.575
"""The middle of the sandbox's car heights (``TrafficConfig.vehicle_height_m`` 1.4-1.75)."""
PROPOSAL_IOU = 0.5
OFF_M = 2.0


def ground_plane_depth(
    bottom_px: np.ndarray, fy: np.ndarray | float, cy: np.ndarray | float, height_m: float
) -> np.ndarray:
    """Depth (m, camera z) of the ground point imaged at row ``bottom_px``; inf at or above
    the horizon. Shapes broadcast."""
    below = np.asarray(bottom_px, dtype=np.float64) - cy
    with np.errstate(divide="ignore"):
        return np.where(below > 0, fy * height_m / below, np.inf)


def height_depth(height_px: np.ndarray, fy: np.ndarray | float, height_m: float) -> np.ndarray:
    """Depth (m) of an object ``height_m`` tall that spans ``height_px`` rows (pinhole)."""
    return fy * height_m / np.maximum(np.asarray(height_px, dtype=np.float64), 1e-9)


def collect(detector: MCFFDetector, data: Path, split: str) -> dict[str, np.ndarray]:
    """One row per visible, proposed car: weather, true depth, the network's depth, the
    frustum's points, the proposal's and the true 2D box, and the camera's fy, cy."""
    rows: list[tuple] = []
    for frame in KittiDataset(data).frames(split):
        assert frame.labels is not None
        cars = frame.labels.select(frame.labels.type == "Car")
        if not len(cars):
            continue
        scale = frame.meta.image_scale if frame.meta is not None else 1.0
        weather = frame.meta.weather if frame.meta is not None else "?"
        rgb, lidar = detector.rgb_proposals(frame), detector.lidar_proposals(frame)
        proposals = merge_proposals(rgb, lidar, detector.config.merge_iou)
        if not len(proposals):
            continue
        raw = detector.raw(frame, proposals)
        overlap = iou_2d(cars.bbox, proposals.boxes)  # (cars, proposals)
        p2 = frame.calib.P2
        for i in np.flatnonzero(visible_cars(cars, scale)):
            j = int(np.argmax(overlap[i]))
            if overlap[i, j] < PROPOSAL_IOU:
                continue
            rows.append(
                (
                    weather,
                    cars.location[i, 2],
                    cars.location[i, 1],
                    raw.boxes[j, 5],
                    raw.point_count[j],
                    *proposals.boxes[j],
                    *cars.bbox[i],
                    p2[1, 1],
                    p2[1, 2],
                )
            )
    names = ("weather", "z", "y", "z_net", "points", "l", "t", "r", "b")
    names += ("gt_l", "gt_t", "gt_r", "gt_b", "fy", "cy")
    columns = list(zip(*rows, strict=True)) if rows else [()] * len(names)
    return {
        name: np.array(col, dtype=object if name == "weather" else np.float64)
        for name, col in zip(names, columns, strict=True)
    }


def summarise(rows: dict[str, np.ndarray]) -> list[dict]:
    """Per weather, depth bin and points group: counts, median |error| and share > 2 m."""
    if not len(rows["z"]):
        return []
    z = rows["z"]
    camera_height = float(np.median(rows["y"]))
    cues = {
        "network": rows["z_net"],
        "ground": ground_plane_depth(rows["b"], rows["fy"], rows["cy"], camera_height),
        "ground, true 2D box": ground_plane_depth(
            rows["gt_b"], rows["fy"], rows["cy"], camera_height
        ),
        "height": height_depth(rows["b"] - rows["t"], rows["fy"], MEAN_CAR_HEIGHT_M),
        "height, true 2D box": height_depth(
            rows["gt_b"] - rows["gt_t"], rows["fy"], MEAN_CAR_HEIGHT_M
        ),
    }
    out = []
    for weather in sorted(set(rows["weather"])):
        for lo, hi in DEPTH_BINS_M:
            for few in (True, False):
                sel = (rows["weather"] == weather) & (z >= lo) & (z < hi)
                sel &= (rows["points"] < FEW_POINTS) if few else (rows["points"] >= FEW_POINTS)
                if not sel.any():
                    continue
                entry = {
                    "weather": weather,
                    "depth_m": f"{lo:g}-{hi:g}" if np.isfinite(hi) else f">={lo:g}",
                    "points": f"< {FEW_POINTS}" if few else f">= {FEW_POINTS}",
                    "cars": int(sel.sum()),
                }
                for name, estimate in cues.items():
                    error = estimate[sel] - z[sel]
                    if name != "network":
                        # The cue's offset to the box centre, fitted on the group itself:
                        # the most favourable reading of the cue.
                        error = error - np.median(error[np.isfinite(error)])
                    entry[name] = (
                        float(np.median(np.abs(error))),
                        float(np.mean(~(np.abs(error) <= OFF_M))),
                    )
                out.append(entry)
    return out


def markdown(summary: list[dict]) -> str:
    cues = [k for k in (summary[0] if summary else {}) if isinstance(summary[0][k], tuple)]
    lines = ["| weather | depth (m) | points | cars | " + " | ".join(cues) + " |"]
    lines.append("|" + "---|" * (4 + len(cues)))
    for e in summary:
        cells = [f"{e[c][0]:.2f} / {e[c][1]:.2f}" for c in cues]
        head = f"| {e['weather']} | {e['depth_m']} | {e['points']} | {e['cars']} | "
        lines.append(head + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, action="append", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--checkpoint", default="default", help="CKPT or default")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    for data in args.data:
        if not (data / "ImageSets" / f"{args.split}.txt").is_file():
            parser.error(f"--data {data}: no split list ImageSets/{args.split}.txt")
    detector = MCFFDetector.from_checkpoint(args.checkpoint)
    parts = [collect(detector, data, args.split) for data in args.data]
    rows = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    summary = summarise(rows)
    print("median |depth error| (m) / share off by more than 2 m")
    print(markdown(summary))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=1) + "\n")


if __name__ == "__main__":
    main()
