"""Which clear-range settings hold per weather? Fit each on calibration frames, judge on validation.

    python studies/clear_range_settings.py --checkpoint CKPT --cal data/cal_4120:calib \\
        --val data/val_4200 --val data/val_fog_4210 [--val DIR[:SPLIT] ...] \\
        [--setting range:3 --setting condition:4 ...] [--cache DIR] [--json OUT]

``CKPT`` holds the bounds (``mcff detector calibrate`` on the calibration
data). The detector runs once per frame with box-wise bounds and its clear
range off, so every detection it reports at its configured threshold is
seen (cached per folder in ``--cache``). Each setting (``BY:BINS``, the
clear range's ``mondrian_by`` and ``mondrian_bins``; the other fields are
``ClearRangeConfig``'s defaults, but ``--detected-share``) is fitted on the calibration frames with
seed 0, as ``mcff detector calibrate`` fits it, and judged on all validation
frames together, per weather: the accounted and detected shares of the
visible cars and the median clear range of the ego's corridor. A validation
folder's default split is ``test``.
"""

from __future__ import annotations

import argparse
import json
import pickle
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from detector.condition import CONDITION_FEATURES
from detector.conformal.clear_range import (
    ClearRangeCalibrator,
    ClearRangeConfig,
    VisibleCars,
    accounted_share,
    stack_frames,
)

WEATHERS = ("clear", "fog", "night", "rain", "camera_failure", "lidar_dropout")


def parse_setting(text: str) -> tuple[str, int]:
    """``"condition:4"`` -> ``("condition", 4)``."""
    by, _, bins = text.partition(":")
    if by not in ("range", "condition") or not bins.isdigit() or int(bins) < 1:
        raise argparse.ArgumentTypeError(f"expected range:N or condition:N, got {text!r}")
    return by, int(bins)


def compare_settings(
    cal: tuple[VisibleCars, np.ndarray],
    val: tuple[VisibleCars, np.ndarray, np.ndarray],
    settings: Sequence[tuple[str, int]],
    seed: int = 0,
    target_detected_share: float | None = None,
) -> list[dict[str, Any]]:
    """One row per setting: ``lambda`` and, for ``"all"`` and each weather present, the
    accounted share, detected share, median ego range (m) and visible cars.

    ``cal`` (cars, phi (n, F)); ``val`` (cars, phi (m, F), weather (m,));
    ``target_detected_share`` step 1's target (None: ``ClearRangeConfig``'s).
    """
    shared = (
        {} if target_detected_share is None else {"target_detected_share": target_detected_share}
    )
    cal_cars, cal_phi = cal
    val_cars, val_phi, weather = val
    rows = []
    for by, bins in settings:
        config = ClearRangeConfig(mondrian_by=by, mondrian_bins=bins, **shared)  # type: ignore[arg-type]
        fitted = ClearRangeCalibrator(config).fit(
            cal_cars, cal_phi, np.random.default_rng(seed), feature_names=CONDITION_FEATURES
        )
        threshold = fitted.score_threshold_
        ranges = fitted.predict(val_phi)
        row: dict[str, Any] = {"setting": f"{by}:{bins}", "lambda": float(threshold)}
        for name in ("all", *WEATHERS):
            keep = np.ones(len(weather), bool) if name == "all" else weather == name
            if not keep.any():
                continue
            frames = np.flatnonzero(keep)
            sub = val_cars.select_frames(frames)
            summary = accounted_share(
                sub.frame,
                sub.x,
                sub.z,
                sub.held(threshold),
                ranges[frames],
                fitted.edges,
                detected=sub.detected(threshold),
            ).summary
            row[name] = {
                "accounted": summary.accounted_share,
                "detected": summary.detected_share,
                "median_ego_range_m": summary.median_ego_range_m,
                "cars": summary.n_cars,
            }
        rows.append(row)
    return rows


def markdown(rows: list[dict[str, Any]]) -> str:
    names = [n for n in ("all", *WEATHERS) if n in rows[0]]
    lines = [
        "| setting | lambda | " + " | ".join(names) + " |",
        "|" + "---|" * (2 + len(names)),
    ]
    for row in rows:
        cells = [
            f"{row[n]['accounted']:.3f} / {row[n]['detected']:.3f} / "
            f"{row[n]['median_ego_range_m']:.1f} m"
            for n in names
        ]
        lines.append(f"| {row['setting']} | {row['lambda']:.4f} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\n(accounted / detected / median ego range)"


def collect(
    checkpoint: str, data: Path, split: str, cache: Path | None
) -> tuple[list[Any], np.ndarray, np.ndarray]:
    """Per-frame cars, condition features (n, F) and weathers (n,) of a split, as
    ``mcff detector calibrate`` collects them for the clear range."""
    from detector.conformal.calibrate import clear_range_inputs, without_clear_range
    from detector.detect import MCFFDetector
    from detector.io.kitti import KittiDataset, read_split

    path = None if cache is None else cache / f"{Path(checkpoint).stem}_{data.name}_{split}.pkl"
    if path is not None and path.is_file():
        return pickle.loads(path.read_bytes())  # type: ignore[no-any-return]
    loaded = MCFFDetector.from_checkpoint(checkpoint)
    detector = without_clear_range(loaded, loaded.calibrators, "boxwise")
    dataset = KittiDataset(data)
    per, phi, weather = [], [], []
    for frame_id in read_split(data, split):
        frame = dataset.frame(frame_id)
        cars, condition = clear_range_inputs(detector, frame)
        per.append(cars)
        phi.append(condition)
        weather.append(frame.meta.weather if frame.meta is not None else "?")
    result = (per, np.stack(phi), np.array(weather))
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(pickle.dumps(result))
    return result


def _folder(text: str, default_split: str) -> tuple[Path, str]:
    data, _, split = text.partition(":")
    return Path(data), split or default_split


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--checkpoint", required=True, help="a checkpoint with box-wise bounds")
    parser.add_argument("--cal", required=True, help="DIR[:SPLIT] (default split calib)")
    parser.add_argument("--val", required=True, action="append", help="DIR[:SPLIT], repeatable")
    parser.add_argument(
        "--setting",
        type=parse_setting,
        action="append",
        default=None,
        help="BY:BINS, repeatable (default range:3 condition:2 condition:3 condition:4)",
    )
    parser.add_argument(
        "--detected-share",
        type=float,
        default=None,
        help="step 1's target detected share (ClearRangeConfig.target_detected_share; "
        "default its 0.93)",
    )
    parser.add_argument("--cache", type=Path, default=None, help="folder for the detections")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    settings = args.setting or [("range", 3), ("condition", 2), ("condition", 3), ("condition", 4)]
    cal_dir, cal_split = _folder(args.cal, "calib")
    per, cal_phi, _ = collect(args.checkpoint, cal_dir, cal_split, args.cache)
    parts = [collect(args.checkpoint, *_folder(v, "test"), args.cache) for v in args.val]
    val = (
        stack_frames([f for p in parts for f in p[0]]),
        np.concatenate([p[1] for p in parts]),
        np.concatenate([p[2] for p in parts]),
    )
    rows = compare_settings((stack_frames(per), cal_phi), val, settings, 0, args.detected_share)
    print(markdown(rows))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        payload = {"checkpoint": args.checkpoint, "cal": args.cal, "val": args.val, "rows": rows}
        args.json.write_text(json.dumps(payload, indent=1) + "\n")


if __name__ == "__main__":
    main()
