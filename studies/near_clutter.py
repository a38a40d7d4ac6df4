"""The LiDAR stage's near-clutter test: how dense points near the sensor are, and its bar swept.

    python studies/near_clutter.py cells --data data/test_mix --weather fog [--json OUT]
    OMP_NUM_THREADS=1 python studies/near_clutter.py time --data data/test_mix --weather clear
    python studies/near_clutter.py sweep --data data/train_mix_f3000 --split test \
        --checkpoint default --bars 0,15,30,60,120,240 --out near_clutter [--json OUT]

``cells``: over one weather's frames, for each range band, the percentiles of
the number of points in the cell (``near_clutter_cell_m``) each non-ground
point lies in, before the test (``LidarProposalConfig.near_clutter_points_1m``,
``detector/lidar_proposals.py``), and the share of the points the test keeps.
``time``: ms a frame of the ground removal and the clustering
(``non_ground_points`` then ``cluster_points``, as the detector runs them) with
the test and without,
alternated round by round on the same frames, best round of each.
``sweep``: ``mcff detector predict`` with ``--lidar-set near_clutter_points_1m=B``
for each bar B (coordinate calibration, the checkpoint's stored calibrators),
then ``mcff detector eval`` over all frames and over each weather; prints
moderate AP3D / AP_BEV / AP2D (R40), MAU and per-coordinate coverage.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from detector.io import kitti as kitti_io
from detector.model.roi import above_ground, non_ground_points
from detector.proposals.lidar import (
    LidarProposalConfig,
    cell_occupancy,
    cluster_points,
    estimate_ground,
    near_clutter,
)
from mcff import detector_commands as detector_cli
from mcff.arguments import float_list, positive_int

BANDS_M = ((1.0, 2.0), (2.0, 3.0), (3.0, 4.0), (4.0, 6.0), (6.0, 8.0))
"""Range bands of the ``cells`` table (metres from the LiDAR)."""

SWEEP_FIGURES = (
    "Car_3d/moderate_R40",
    "Car_bev/moderate_R40",
    "Car_2d/moderate_R40",
    "MAU",
    "coverage_coordinate",
    "num_detections",
)


def frames_of(data: Path, split: str, weather: str | None) -> list[str]:
    """The split's frame ids, only those of ``weather`` (the frame's meta) when given."""
    ids = kitti_io.read_split(data, split)
    if weather is None:
        return ids
    return [i for i in ids if kitti_io.read_meta(kitti_io.meta_path(data, i)).weather == weather]


def cells(args: argparse.Namespace) -> dict[str, object]:
    config = LidarProposalConfig()
    ids = frames_of(args.data, args.split, args.weather)
    if not ids:
        raise SystemExit(f"no frames of weather {args.weather!r} in {args.data} ({args.split})")
    ranges, counts, kept = [], [], []
    for frame_id in ids:
        points = kitti_io.read_velodyne(kitti_io.frame_paths(args.data, frame_id).velodyne)
        plane = estimate_ground(points, config)
        above = points[above_ground(points, plane, config.ground_clearance_m)]
        r = np.linalg.norm(above[:, :3], axis=1)
        near = r < BANDS_M[-1][1]
        ranges.append(r[near])
        x, y, z = above[:, 0], above[:, 1], above[:, 2]
        counts.append(cell_occupancy(x[near], y[near], z[near], config.near_clutter_cell_m)[0])
        kept.append(~near_clutter(x, y, z, config)[near])
    r, c, k = np.concatenate(ranges), np.concatenate(counts), np.concatenate(kept)
    weather = args.weather or "all weathers"
    print(f"{len(ids)} frames ({weather}), cells of {config.near_clutter_cell_m} m")
    print("| range (m) | points | cell count p10 / p50 / p90 / p99 | kept by the test |")
    print("|---|---|---|---|")
    rows = []
    for lo, hi in BANDS_M:
        band = (r >= lo) & (r < hi)
        if not band.any():
            continue
        percentiles = [float(v) for v in np.percentile(c[band], [10, 50, 90, 99])]
        count, share = int(band.sum()), float(k[band].mean())
        pct = " / ".join(f"{v:g}" for v in percentiles)
        print(f"| {lo:g}-{hi:g} | {count} | {pct} | {share:.3f} |")
        rows.append(
            {"band_m": [lo, hi], "points": count, "cell_count_p10_p50_p90_p99": percentiles}
            | {"kept": share}
        )
    return {"frames": len(ids), "weather": args.weather, "rows": rows}


def timing(args: argparse.Namespace) -> dict[str, object]:
    ids = frames_of(args.data, args.split, args.weather)[: args.frames]
    if not ids:
        raise SystemExit(f"no frames of weather {args.weather!r} in {args.data} ({args.split})")
    clouds = [kitti_io.read_velodyne(kitti_io.frame_paths(args.data, i).velodyne) for i in ids]
    configs = {
        "with": LidarProposalConfig(),
        "without": LidarProposalConfig(near_clutter_points_1m=0.0),
    }
    planes = [estimate_ground(points, configs["with"]) for points in clouds]
    rounds: dict[str, list[float]] = {name: [] for name in configs}
    for _ in range(args.rounds):
        for name, config in configs.items():
            start = time.perf_counter()
            for points, plane in zip(clouds, planes, strict=True):
                above = non_ground_points(points, config, plane)
                cluster_points(above, config, plane, clutter_removed=True)  # as detect does
            rounds[name].append((time.perf_counter() - start) * 1e3 / len(clouds))
    best = {name: min(values) for name, values in rounds.items()}
    print(
        f"{len(ids)} frames ({args.weather or 'all weathers'}), best of {args.rounds} rounds: "
        f"{best['with']:.3f} ms a frame with the test, {best['without']:.3f} without "
        f"(+{best['with'] - best['without']:.3f} ms)"
    )
    return {"frames": len(ids), "weather": args.weather, "best_ms": best, "rounds_ms": rounds}


def sweep(args: argparse.Namespace) -> dict[str, object]:
    weathers = [None, *args.weather_list]
    results = []
    for bar in args.bars:
        pred = args.out / f"bar_{bar:g}"
        status = detector_cli.main(
            [
                "detector",
                "predict",
                "--data",
                str(args.data),
                "--split",
                args.split,
                "--checkpoint",
                args.checkpoint,
                "--calibration",
                "coordinate",
                "--lidar-set",
                f"near_clutter_points_1m={bar}",
                "--out",
                str(pred),
                "--overwrite",
                "--no-progress",
            ]
        )
        if status != 0:
            raise SystemExit(status)
        for weather in weathers:
            out = args.out / f"bar_{bar:g}_{weather or 'all'}.json"
            argv = ["detector", "eval", "--data", str(args.data), "--split", args.split]
            argv += ["--pred", str(pred), "--json", str(out)]
            argv += ["--weather", weather] if weather else []
            if detector_cli.main(argv) != 0:
                raise SystemExit(f"eval of {pred} ({weather or 'all'}) failed")
            figures = json.loads(out.read_text())
            results.append(
                {"bar": bar, "weather": weather or "all"}
                | {name: figures[name] for name in SWEEP_FIGURES}
                | {"matched": figures["num_matched"], "frames": figures["num_frames"]}
            )
    print(
        "| weather (frames) | bar | AP3D mod | AP_BEV mod | AP2D mod | MAU (m) | coverage "
        "| detections |"
    )
    print("|---|---|---|---|---|---|---|---|")
    digits = (2, 2, 2, 3, 3, 0)
    for row in results:
        # eval writes null for MAU and coverage when nothing matched
        texts = [
            "-" if row[name] is None else f"{row[name]:.{d}f}"
            for name, d in zip(SWEEP_FIGURES, digits, strict=True)
        ]
        print(f"| {row['weather']} ({row['frames']}) | {row['bar']:g} | {' | '.join(texts)} |")
    return {
        "data": str(args.data),
        "split": args.split,
        "checkpoint": args.checkpoint,
        "rows": results,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    modes = parser.add_subparsers(dest="mode", required=True)
    ce = modes.add_parser("cells", help="cell counts of the non-ground points by range")
    ti = modes.add_parser("time", help="ms a frame of ground removal and clustering")
    sw = modes.add_parser("sweep", help="AP, MAU and coverage at each bar of the test")
    for p in (ce, ti, sw):
        p.add_argument("--data", type=Path, required=True, help="KITTI-layout folder")
        p.add_argument("--split", default="test", help="split list (default test)")
        p.add_argument("--json", type=Path, default=None, help="write the figures here")
    for p in (ce, ti):
        p.add_argument("--weather", default=None, help="only this weather's frames (frame meta)")
    ti.add_argument("--frames", type=positive_int, default=20, help="frames timed (the first)")
    ti.add_argument("--rounds", type=positive_int, default=5)
    sw.add_argument("--checkpoint", default="default", help="CKPT or 'default'")
    sw.add_argument("--bars", type=float_list, required=True, help="e.g. 0,30,60")
    sw.add_argument(
        "--weather",
        dest="weather_list",
        type=lambda text: [w for w in text.split(",") if w],
        default=["fog", "clear"],
        help="weathers evaluated apart as well (default fog,clear)",
    )
    sw.add_argument("--out", type=Path, required=True, help="folder of the predictions and JSON")
    args = parser.parse_args(argv)
    payload = {"cells": cells, "time": timing, "sweep": sweep}[args.mode](args)
    if args.json is not None:
        args.json.write_text(json.dumps(payload, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
