"""Time exact 3D IoU on 1000 x 1000 KITTI-like boxes, one thread.

    python bench/iou.py [--json OUT] [--n 1000] [--repeats 5] [--seed 0]

The scene: ``n`` ground-truth cars in lanes over a 30 m x 70 m road ahead of
the camera (dense enough that neighbours touch) and ``n`` detections, each a
jittered copy of a random ground truth, so that many pairs overlap and the
exact clipping path, not only the bounding-circle rejection, is timed.
"""

from __future__ import annotations

import os

# One thread, fixed before numpy loads its BLAS (the benchmark's stated setting).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from detector.boxes.iou import iou_3d  # noqa: E402


def kitti_like_scene(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, 7) ground-truth and (n, 7) detected camera boxes ``h, w, l, x, y, z, ry``."""
    lanes = np.array([-10.5, -7.0, -3.5, 0.0, 3.5, 7.0, 10.5])
    h = rng.normal(1.53, 0.14, n).clip(1.2, 2.2)
    w = rng.normal(1.63, 0.10, n).clip(1.3, 2.0)
    length = rng.normal(3.88, 0.43, n).clip(3.0, 5.5)
    x = rng.choice(lanes, n) + rng.normal(0.0, 0.6, n)
    z = rng.uniform(3.0, 73.0, n)
    y = 1.65 + 0.02 * z + rng.normal(0.0, 0.05, n)  # a road sloping gently away
    # Mostly driving along the lanes (ry ~ -pi/2 is heading +z), some parked askew.
    ry = np.where(rng.random(n) < 0.5, -np.pi / 2, np.pi / 2) + rng.normal(0.0, 0.1, n)
    askew = rng.random(n) < 0.2
    ry[askew] = rng.uniform(-np.pi, np.pi, askew.sum())
    gt = np.stack([h, w, length, x, y, z, ry], axis=1)

    src = gt[rng.integers(0, n, n)]
    det = src.copy()
    det[:, :3] *= rng.normal(1.0, 0.03, (n, 3))
    det[:, 3:6] += rng.normal(0.0, [0.15, 0.05, 0.3], (n, 3))
    det[:, 6] += rng.normal(0.0, 0.05, n)
    return gt, det


def main(argv: list[str] | None = None) -> dict[str, object]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    parser.add_argument("--n", type=int, default=1000, help="boxes on each side")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs (best and median)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    gt, det = kitti_like_scene(np.random.default_rng(args.seed), args.n)
    iou = iou_3d(det, gt)  # warm-up, and the overlap statistics
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        iou_3d(det, gt)
        times.append(time.perf_counter() - start)
    tracemalloc.start()
    iou_3d(det, gt)
    peak_bytes = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()

    result: dict[str, object] = {
        "benchmark": "iou_3d",
        "pairs": args.n * args.n,
        "overlapping_pairs": int((iou > 0).sum()),
        "pairs_iou_ge_0.7": int((iou >= 0.7).sum()),
        "seconds_best": min(times),
        "seconds_median": float(np.median(times)),
        "repeats": args.repeats,
        "peak_traced_mib": peak_bytes / 2**20,
        "threads": 1,
        "seed": args.seed,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    print(
        f"iou_3d {args.n} x {args.n}: best {result['seconds_best']:.3f} s, "
        f"median {result['seconds_median']:.3f} s over {args.repeats} runs; "
        f"{result['overlapping_pairs']} pairs overlap, "
        f"peak traced memory {result['peak_traced_mib']:.0f} MiB"
    )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main()
