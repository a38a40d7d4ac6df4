"""Latency of several detector checkpoints side by side, on the same frames.

    OMP_NUM_THREADS=1 python bench/detector_latency.py --data data/test_clear \
        --checkpoint default --checkpoint runs/mcff_fast_cal.pt --rounds 3 --json OUT

``--eager`` adds, after each checkpoint, the same checkpoint with its eager
networks (``DetectorConfig.frozen_graphs=False``).

Each round runs ``mcff detector bench``'s measurement (:func:`detector.bench.run_bench`,
one torch thread, coordinate calibration where stored) once per checkpoint, in
turn, so that a slow spell of a shared machine falls on every checkpoint alike.
The table gives, per checkpoint and K, the median over rounds of each stage's
per-round median, and the whole frame's ratio to the first checkpoint
(computed round by round, then the median taken). Timings are noisy; compare
the ratios, not the milliseconds of different runs.

Each round also times a fixed machine reference (:func:`reference_ms`: torch
matrix products and a numpy sort on one thread, the two kinds of work a
frame does), so that runs of different days can be read against the
machine's speed then: ``total / reference`` per checkpoint and K. It does
not see other jobs' contention for the caches: on 2026-12-22 it took
2.1-2.5 ms beside one training and beside two, while a frame took 10.8 and
18.2 ms; compare runs made under the same load.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from detector.bench import LatencyBenchConfig, load_bench_detector, run_bench
from detector.detect import STAGES
from detector.io import kitti as kitti_io
from mcff.arguments import positive_int, positive_int_list


def reference_ms(repeats: int = 20) -> float:
    """Ms, on one torch thread, of a fixed workload: a machine-speed yardstick.

    The median of two chained products of 256 x 256 float32 matrices plus the
    median of ten sorts of 20,000 float32 values (about as much torch as numpy
    time; timed in separate loops, since interleaved they slow each other
    several-fold here); inputs from a fixed seed, two warm-up passes each.
    """
    rng = np.random.default_rng(0)
    a = torch.from_numpy(rng.standard_normal((256, 256), dtype=np.float32))
    values = rng.standard_normal(20_000, dtype=np.float32)

    def products() -> None:
        b = a
        for _ in range(2):
            b = torch.tanh(a @ b)  # tanh keeps the chain's values bounded

    def sorts() -> None:
        for _ in range(10):
            np.sort(values)

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        total = 0.0
        for work in (products, sorts):
            times = []
            for _ in range(repeats + 2):
                start = time.perf_counter()
                work()
                times.append((time.perf_counter() - start) * 1e3)
            total += float(np.median(times[2:]))
    finally:
        torch.set_num_threads(previous)
    return total


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="KITTI-layout folder")
    parser.add_argument("--split", default="test", help="the frames' split list")
    parser.add_argument("--checkpoint", action="append", required=True, help="repeatable")
    parser.add_argument("--objects", type=positive_int_list, default=(1, 5, 10))
    parser.add_argument("--rounds", type=positive_int, default=3)
    parser.add_argument("--repeats", type=positive_int, default=20, help="passes per frame")
    parser.add_argument("--frames", type=positive_int, default=5)
    parser.add_argument(
        "--eager",
        action="store_true",
        help="also time each checkpoint's eager networks, a row 'NAME (eager)' after its own",
    )
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    if len(set(args.checkpoint)) != len(args.checkpoint):
        parser.error("--checkpoint: each checkpoint once")
    # Bad files fail before any timing.
    names, detectors = [], []
    for checkpoint in args.checkpoint:
        names.append(checkpoint)
        detectors.append(load_bench_detector(checkpoint))
        if args.eager:
            names.append(f"{checkpoint} (eager)")
            detectors.append(load_bench_detector(checkpoint, frozen_graphs=False))
    dataset = kitti_io.KittiDataset(args.data)
    frames = [dataset.frame(i) for i in kitti_io.read_split(args.data, args.split)[: args.frames]]
    config = LatencyBenchConfig(objects=args.objects, threads=(1,), repeats=args.repeats)

    # medians[c][k][stage]: one per-round median per round
    medians: list[dict[int, dict[str, list[float]]]] = [
        {k: {s: [] for s in STAGES} for k in args.objects} for _ in detectors
    ]
    reference: list[float] = []
    for round_ in range(args.rounds):
        reference.append(reference_ms(args.repeats))
        for c, detector in enumerate(detectors):
            result = run_bench(detector, frames, config)
            for k in args.objects:
                for stage in STAGES:
                    medians[c][k][stage].append(result.get(k, 1, stage).median_ms)
            print(f"round {round_ + 1}/{args.rounds}: {names[c]} done", flush=True)

    rows = []
    for c, name in enumerate(names):
        for k in args.objects:
            total = np.asarray(medians[c][k]["total"])
            ratio = total / np.asarray(medians[0][k]["total"])
            rows.append(
                {
                    "checkpoint": name,
                    "objects": k,
                    "median_ms": {s: float(np.median(v)) for s, v in medians[c][k].items()},
                    "round_medians_ms": {s: list(map(float, v)) for s, v in medians[c][k].items()},
                    "total_ratio_to_first": float(np.median(ratio)),
                    "total_per_reference": float(np.median(total / np.asarray(reference))),
                }
            )
    print(f"machine reference: {np.median(reference):.3f} ms (median of {args.rounds} rounds)")
    header = "| checkpoint | K | " + " | ".join(STAGES) + " | total / first | total / reference |"
    print(header)
    print("|" + "---|" * (len(STAGES) + 4))
    for row in rows:
        cells = " | ".join(f"{row['median_ms'][s]:.2f}" for s in STAGES)
        print(
            f"| {row['checkpoint']} | {row['objects']} | {cells} | "
            f"{row['total_ratio_to_first']:.3f} | {row['total_per_reference']:.2f} |"
        )
    if args.json is not None:
        payload = {
            "rows": rows,
            "frames": [f.frame_id for f in frames],
            "rounds": args.rounds,
            "reference_ms": reference,
        }
        args.json.write_text(json.dumps(payload, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
