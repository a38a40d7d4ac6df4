"""Time a full KITTI-style evaluation (2D, BEV, 3D x 3 difficulties) on synthetic frames.

    python bench/kitti_eval.py [--frames 1000] [--seed 0] [--json OUT] [--bounds]

Frames hold 0-12 cars (some Vans, occluded, truncated or small), a DontCare
region, noisy detections of most objects and a few false positives, drawn
from one seeded generator. The evaluation runs on one thread; the time
excludes building the frames. ``--bounds`` also times the uncertainty metrics
and the uncertainty-aware AP3D on +-0.3 m bounds.
"""

from __future__ import annotations

import os

# One core: BLAS/OpenMP pools must be sized before numpy loads.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from detector.boxes.geometry import boxes_to_corners  # noqa: E402
from detector.frames import ObjectLabels  # noqa: E402
from detector.metrics.kitti_eval import evaluate  # noqa: E402
from detector.metrics.uncertainty import evaluate_with_uncertainty  # noqa: E402

FOCAL_PX = 721.5
"""KITTI's P2 focal length: the 2D box height is about f h / z."""


def _labels(
    rng: np.random.Generator, boxes: np.ndarray, types: np.ndarray, score: np.ndarray | None
) -> ObjectLabels:
    n = len(boxes)
    z = np.maximum(boxes[:, 5], 1.0)
    height_px = FOCAL_PX * boxes[:, 0] / z
    width_px = FOCAL_PX * boxes[:, 2] / z
    u = 621.0 + FOCAL_PX * boxes[:, 3] / z
    v = 187.0 + FOCAL_PX * boxes[:, 4] / z
    bbox = np.stack([u - width_px / 2, v - height_px, u + width_px / 2, v], axis=1)
    return ObjectLabels(
        type=types,
        truncated=rng.choice([0.0, 0.1, 0.25, 0.45], n, p=[0.7, 0.1, 0.1, 0.1]),
        occluded=rng.choice([0, 1, 2, 3], n, p=[0.6, 0.2, 0.15, 0.05]),
        alpha=np.zeros(n),
        bbox=bbox,
        dimensions=boxes[:, :3],
        location=boxes[:, 3:6],
        rotation_y=boxes[:, 6],
        score=score,
    )


def synthetic_frame(rng: np.random.Generator) -> tuple[ObjectLabels, ObjectLabels]:
    """(ground truth, detections) of one frame."""
    n = int(rng.integers(0, 13))
    size = np.array([1.52, 1.63, 3.88]) + rng.normal(0, 0.1, (n, 3))
    # Cars on a grid of lanes and depths so that ground truth rarely overlaps.
    x = rng.choice(np.arange(-12.0, 13.0, 4.0), n) + rng.normal(0, 0.3, n)
    z = rng.choice(np.arange(8.0, 70.0, 6.0), n, replace=n > 11) + rng.normal(0, 0.5, n)
    gt_boxes = np.column_stack([size, x, np.full(n, 1.65), z, rng.uniform(-np.pi, np.pi, n)])
    types = rng.choice(np.array(["Car", "Van"]), n, p=[0.85, 0.15])
    gt = _labels(rng, gt_boxes, types, None)
    dontcare = ObjectLabels(
        type=np.array(["DontCare"]),
        truncated=np.array([-1.0]),
        occluded=np.array([-1]),
        alpha=np.array([-10.0]),
        bbox=np.array([[900.0, 150.0, 1000.0, 200.0]]),
        dimensions=np.array([[-1.0, -1.0, -1.0]]),
        location=np.array([[-1000.0, -1000.0, -1000.0]]),
        rotation_y=np.array([-10.0]),
    )
    gt = ObjectLabels.concatenate([gt, dontcare])

    found = rng.uniform(size=n) < 0.8
    noise = np.column_stack(
        [
            rng.normal(0, 0.05, (n, 3)),
            rng.normal(0, 0.1, n),
            rng.normal(0, 0.05, n),
            rng.normal(0, 0.2, n),
            rng.normal(0, 0.05, n),
        ]
    )
    det_boxes = (gt_boxes + noise)[found]
    n_fp = int(rng.integers(0, 4))
    fp = np.column_stack(
        [
            np.tile([1.5, 1.6, 3.9], (n_fp, 1)),
            rng.uniform(-15, 15, n_fp),
            np.full(n_fp, 1.65),
            rng.uniform(5, 70, n_fp),
            rng.uniform(-np.pi, np.pi, n_fp),
        ]
    )
    det_boxes = np.concatenate([det_boxes, fp]).reshape(-1, 7)
    det_boxes[:, :3] = np.abs(det_boxes[:, :3])
    k = len(det_boxes)
    score = np.concatenate([rng.uniform(0.3, 1.0, k - n_fp), rng.uniform(0.0, 0.7, n_fp)])
    dt = _labels(rng, det_boxes, np.full(k, "Car"), score)
    return gt, dt


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--bounds", action="store_true", help="also time uncertainty metrics")
    args = parser.parse_args(argv)
    if args.frames < 1:
        parser.error(f"--frames must be >= 1, got {args.frames}")

    rng = np.random.default_rng(args.seed)
    frames = [synthetic_frame(rng) for _ in range(args.frames)]
    gt = [g for g, _ in frames]
    dt = [d for _, d in frames]
    n_gt = sum(len(g) for g in gt)
    n_dt = sum(len(d) for d in dt)

    start = time.perf_counter()
    result = evaluate(gt, dt)
    seconds = time.perf_counter() - start
    print(f"{args.frames} frames, {n_gt} gt rows, {n_dt} detections")
    print(result.table())
    print(f"evaluation (2D, BEV, 3D x easy/moderate/hard, one thread): {seconds:.2f} s")
    figures: dict[str, object] = {
        "frames": args.frames,
        "seed": args.seed,
        "gt_rows": n_gt,
        "detections": n_dt,
        "eval_seconds": seconds,
        **result.to_dict(),
    }
    if args.bounds:
        corners = [boxes_to_corners(d.boxes) for d in dt]
        start = time.perf_counter()
        full, unc = evaluate_with_uncertainty(
            gt, dt, [c - 0.3 for c in corners], [c + 0.3 for c in corners]
        )
        unc_seconds = time.perf_counter() - start
        print(unc.table())
        print(f"evaluation with uncertainty metrics and AP3D_unc: {unc_seconds:.2f} s")
        figures.update(full.to_dict())
        figures["eval_with_uncertainty_seconds"] = unc_seconds
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=1, sort_keys=True) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
